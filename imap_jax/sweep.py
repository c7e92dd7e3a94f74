"""Hyperparameter sweeps in one compiled call: `python -m imap_jax sweep LR=1e-4,3e-4 ENT_COEF=0,0.01`.

    make sweep ENV=halfcheetah SEEDS=3 LR=1e-4,3e-4 ENT_COEF=0,0.01    # 2 x 2 points x 3 seeds

A `KEY=a,b,...` override makes a grid axis; the grid is the product of the axes. Every
(point, seed) pair is one slot of a single vmapped axis of `P x S` training runs, compiled once:
the swept values enter the compiled program as traced arrays (one per slot) instead of Python
constants, so only keys that change no array shape and no Python branch can be swept
(`SWEEPABLE`); any other key is refused with a sentence before anything compiles. Every point
uses the same `S` seeds (seed `s` of each point starts from the same key), so points differ only
by their hyperparameters.

Writes `runs/sweep_<env>_<algo>_<time>/`: `config.json` (the base config), `grid.json` (the
points, slot `p * S + s` = point `p`, seed `s`), `metrics.jsonl` (per iteration: each slot's
training return), `actor.msgpack` (every slot's final actor; `imap_jax.load_policy(dir,
seed=p * S + s)`), `summary.json` and `table.md` (final training return per point: mean +- std
over seeds) and `final_return.png`. No checkpoints or resume: a sweep is one compiled run; the
NaN guard inside the compiled iteration keeps a bad update out and the point is reported with
`finite = 0`.
"""
from __future__ import annotations

import copy
import itertools
import json
import math
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from imap_jax.config import Config, ConfigError, key_value, parse_overrides
from imap_jax.keys import missing_extra
from imap_jax.train import FINITE_KEY, RETURN_KEY, Trainer

# Float keys read only inside the compiled math (no shapes, no Python branches); each is
# checked by tracing every variant with all of them traced (tests/imap_jax/test_sweep.py).
SWEEPABLE = ("lr", "ent_coef", "clip_eps", "value_coef", "value_clip", "max_grad_norm", "gamma",
             "gae_lambda", "rm_lr", "beta", "chi2_coef", "ev_clip")


def split_grid(overrides: Sequence[str]) -> Tuple[Dict[str, List[str]], List[str]]:
    """`KEY=a,b` overrides -> `({key: [a, b]}, the other overrides)`; a non-sweepable key with
    several values raises `ConfigError` saying why."""
    grid, rest = {}, []
    for arg in overrides:
        name, value = key_value(arg)
        if "," not in value:
            rest.append(arg)
            continue
        values = [v.strip() for v in value.split(",") if v.strip()]
        if name not in SWEEPABLE:
            raise ConfigError(
                f"{name.upper()}={value} cannot be swept in one compiled call: it changes array shapes "
                f"or the compiled program; sweepable keys are {', '.join(k.upper() for k in SWEEPABLE)} "
                f"(run separate `make train` runs for {name.upper()}).")
        if name in grid:
            raise ConfigError(f"{name.upper()} is given twice; give its values once, comma-separated.")
        grid[name] = values
    return grid, rest


def grid_points(base: Config, grid: Dict[str, List[str]]) -> List[Dict[str, float]]:
    """The product of the axes as `[{key: value}]`, each point validated as a full Config."""
    keys = list(grid)
    points = []
    for combo in itertools.product(*(grid[k] for k in keys)):
        point_config = parse_overrides([f"{k}={v}" for k, v in zip(keys, combo)], base=base)
        points.append({k: float(getattr(point_config, k)) for k in keys})
    return points


def traced_config(config: Config, values: Dict[str, jax.Array]) -> Config:
    """A copy of a validated Config with some float fields replaced by traced arrays (no
    re-validation: the points were validated with Python numbers in `grid_points`)."""
    out = copy.copy(config)
    for key, value in values.items():
        object.__setattr__(out, key, value)
    return out


class SweepRunner:
    """Compiled, vmapped-over-(point, seed) training for a grid of `SWEEPABLE` values."""

    def __init__(self, config: Config, points: List[Dict[str, float]]):
        self.config, self.points = config, points
        probe = Trainer(config)
        if probe.host_judge:
            raise ConfigError("a sweep runs in one compiled call; JUDGE=llm and SPLIT_UPDATE=true label "
                              "on the host, so sweep them with separate runs.")
        self.env = probe.env
        seeds = config.seeds
        self.keys = jnp.tile(jax.random.split(jax.random.PRNGKey(config.seed), seeds), (len(points), 1))
        keys = list(points[0])
        self.values = {k: jnp.repeat(jnp.asarray([p[k] for p in points], jnp.float32), seeds) for k in keys}

        def trainer(values):
            return Trainer(traced_config(config, values))

        self.init = jax.jit(jax.vmap(lambda key, v: trainer(v).init(key)))
        self._chunks = {}

        def chunk(state, values, n):   # guarded iterations (Trainer.learn): finite = 0 on a bad update
            return trainer(values).chunk(state, n)

        self._chunk = chunk

    @property
    def num_slots(self) -> int:
        return len(self.points) * self.config.seeds

    def run_iterations(self, state, n: int):
        """Advance every (point, seed) slot by `n` iterations: `-> (state, metrics [P*S, n])`."""
        if n not in self._chunks:
            self._chunks[n] = jax.jit(jax.vmap(lambda s, v: self._chunk(s, v, n)), donate_argnums=0)
        return self._chunks[n](state, self.values)


def _final(curve: np.ndarray) -> float:
    finite = curve[~np.isnan(curve)]
    return float(finite[-1]) if finite.size else float("nan")


def summarize(points: List[Dict[str, float]], seeds: int, returns: np.ndarray,
              finite: np.ndarray) -> List[Dict[str, Any]]:
    """Per point: the final training return of each seed (its last iteration with a finished
    episode), mean and std over seeds, and whether every update was applied."""
    rows = []
    for p, point in enumerate(points):
        finals = [_final(returns[p * seeds + s]) for s in range(seeds)]
        rows.append({"point": point, "slots": list(range(p * seeds, (p + 1) * seeds)),
                     "final_return_per_seed": finals, "mean": float(np.nanmean(finals)),
                     "std": float(np.nanstd(finals)), "finite": bool(np.all(finite[p * seeds:(p + 1) * seeds] > 0.5))})
    return rows


def markdown(rows: List[Dict[str, Any]], seeds: int) -> str:
    keys = list(rows[0]["point"])
    lines = [f"Final training return per point (mean ± std over {seeds} seeds):", "",
             "| " + " | ".join(k.upper() for k in keys) + " | final return | per seed |",
             "|---" * (len(keys) + 2) + "|"]
    for r in sorted(rows, key=lambda r: -r["mean"] if math.isfinite(r["mean"]) else math.inf):
        flag = "" if r["finite"] else " (a bad update was rejected)"
        lines.append("| " + " | ".join(f"{r['point'][k]:g}" for k in keys)
                     + f" | {r['mean']:.2f} ± {r['std']:.2f}{flag} | "
                     + ", ".join(f"{x:.1f}" for x in r["final_return_per_seed"]) + " |")
    return "\n".join(lines) + "\n"


def plot(rows: List[Dict[str, Any]], path: Path) -> Optional[Path]:
    """`final_return.png`; without matplotlib (the core install) one note and None."""
    try:
        import matplotlib
    except ImportError:
        import sys

        print(f"note: {missing_extra('the sweep plot ' + path.name, 'matplotlib')}; skipped "
              f"(table.md has the same numbers).", file=sys.stderr)
        return None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [", ".join(f"{k}={v:g}" for k, v in r["point"].items()) for r in rows]
    fig, ax = plt.subplots(figsize=(max(4.0, 1.1 * len(rows)), 3.4))
    for i, r in enumerate(rows):
        ax.scatter([i] * len(r["final_return_per_seed"]), r["final_return_per_seed"], s=12, color="grey")
    ax.errorbar(range(len(rows)), [r["mean"] for r in rows], yerr=[r["std"] for r in rows],
                fmt="o", color="C0", capsize=3)
    ax.set_xticks(range(len(rows)), labels, rotation=30, ha="right", fontsize=7)
    ax.set_ylabel("final training return")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run(config: Config, points: List[Dict[str, float]], run_dir: Optional[Path] = None,
        progress: bool = True) -> Dict[str, Any]:
    """Train every (point, seed) slot in chunks of one compiled call; write the sweep directory."""
    from tqdm import tqdm

    from imap_jax.checkpoint import save_actor, write_json_atomic
    from imap_jax.checkpoint import CONFIG_FILE, METRICS_FILE
    from imap_jax.host import chunks

    stamp = time.strftime("%Y%m%d_%H%M%S", time.gmtime())
    run_dir = Path(run_dir or Path(config.out_dir) / f"sweep_{config.env}_{config.algo}_{stamp}")
    runner = SweepRunner(config, points)   # builds the env before the sweep folder exists
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json_atomic(run_dir / CONFIG_FILE, config.to_dict())
    write_json_atomic(run_dir / "grid.json", {"points": points, "seeds": config.seeds,
                                              "slot": "point * seeds + seed"})
    state = runner.init(runner.keys, runner.values)
    returns, finite, done, start = [], [], 0, time.time()
    bar = tqdm(total=config.num_iterations * config.batch_size, unit="step", unit_scale=True,
               disable=not progress, desc=f"sweep {config.env} {config.algo} x{runner.num_slots}")
    try:
        with open(run_dir / METRICS_FILE, "w") as log:
            for state, metrics, first, n in chunks(runner, state):
                metrics = jax.device_get(metrics)
                returns.append(np.asarray(metrics[RETURN_KEY], np.float64))
                finite.append(np.asarray(metrics[FINITE_KEY]))
                for j in range(n):
                    col = metrics[RETURN_KEY][:, j]
                    log.write(json.dumps({"iteration": first + j + 1,
                                          "env_steps": (first + j + 1) * config.batch_size,
                                          RETURN_KEY + "_per_slot": [None if np.isnan(x) else float(x) for x in col],
                                          "finite_per_slot": [float(x) for x in metrics[FINITE_KEY][:, j]]}) + "\n")
                log.flush()
                done = first + n
                bar.update(n * config.batch_size)
    finally:
        bar.close()
    save_actor(run_dir, state.params.actor, done)
    rows = summarize(points, config.seeds, np.concatenate(returns, axis=1), np.concatenate(finite, axis=1).min(1))
    wall = time.time() - start
    summary = {"env": config.env, "algo": config.algo, "seeds": config.seeds, "points": rows,
               "iterations": done, "env_steps_per_seed": done * config.batch_size, "wall_s": round(wall, 1),
               "env_steps_per_s": round(done * config.batch_size * runner.num_slots / max(wall, 1e-9), 1),
               "run_dir": str(run_dir)}
    write_json_atomic(run_dir / "summary.json", summary)
    (run_dir / "table.md").write_text(markdown(rows, config.seeds))
    plot(rows, run_dir / "final_return.png")
    return summary


def main(overrides: List[str]) -> int:
    """`sweep` with at least one `KEY=a,b` axis: parse, validate every point, run, print the table."""
    import sys

    try:
        grid, rest = split_grid(overrides)
        base = parse_overrides(rest)
        points = grid_points(base, grid)
        summary = run(base, points)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(markdown(summary["points"], base.seeds))
    print(json.dumps({k: v for k, v in summary.items() if k != "points"}, indent=2))
    return 0
