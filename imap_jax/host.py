"""The host loop you can trust: checkpoints, resume, a NaN guard, JSON lines and TensorBoard.

    summary = run(config, run_dir)                 # a fresh run
    summary = run(config_of(run_dir), run_dir, resume=True)   # continue a killed run

What it adds to the compiled training pieces of `imap_jax.train`:

- Checkpoints (`imap_jax.checkpoint`, orbax): chunks end on multiples of `CKPT_EVERY` iterations
  and at the end of the run; each such boundary saves the whole carried `TrainState` of every
  seed atomically into `<run_dir>/checkpoints/<iteration>`, keeping the newest `CKPT_KEEP`, and
  the actor parameters alone into `<run_dir>/actor.msgpack` (what `imap_jax.load_policy` reads).
- Resume: the newest checkpoint is restored into the state's structure, `metrics.jsonl` is cut
  back to the checkpointed iteration (lines written after it are recomputed, never duplicated)
  and appended to; TensorBoard purges events past it. 2 + 2 iterations with a restart in
  between give bitwise the same parameters as 4 straight (tests/imap_jax/test_checkpoint_resume.py).
- NaN guard, inside the compiled step: an iteration whose losses are non-finite or above
  `LOSS_LIMIT` in magnitude, or whose new parameters are non-finite, is not applied (the carried
  state stays the last good one) and reports `finite = 0`. The host loop then stops with
  `NonFiniteLoss` naming the iteration, the seed and the offending losses; no checkpoint is
  written after it, so the newest one on disk is the last good one.
- Sharding: the seed axis of the state lives on a `jax.sharding` mesh over this process's
  devices (`imap_jax.parallel`), so `SEEDS=N` splits over GPUs unchanged; one device is plain
  vmap. Multi-host: see docs/runs.md.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from imap_jax import parallel
from imap_jax.checkpoint import Checkpointer, save_actor, write_json_atomic
from imap_jax.config import Config
from imap_jax.train import Runner, Trainer

FINITE_KEY = "finite"
LOSS_MARK = "loss"          # metrics whose name contains this are the guarded losses
CKPT_DIR = "checkpoints"
TB_DIR = "tb"
METRICS_FILE = "metrics.jsonl"
CONFIG_FILE = "config.json"
RETURN_KEY = "train/episode_return"


def _to_json(value):
    value = float(value)
    return None if math.isnan(value) else value


def run_dir_for(config: Config) -> Path:
    stamp = time.strftime("%Y%m%d_%H%M%S", time.gmtime())
    return Path(config.out_dir) / f"{config.env}_{config.algo}_{stamp}"


class NonFiniteLoss(RuntimeError):
    """Raised by the host loop when an iteration's loss is NaN/inf or exploded."""


class ResumeError(RuntimeError):
    """A run directory that cannot be resumed (no config or no checkpoint)."""


# -- inside jit ----------------------------------------------------------------------------------

def update_is_finite(metrics: Dict[str, jax.Array], params: Any, loss_limit: float) -> jax.Array:
    """`[]` bool: every loss metric finite with |loss| <= loss_limit, every parameter finite."""
    ok = jnp.array(True)
    for name, value in metrics.items():
        if LOSS_MARK in name:
            ok &= jnp.all(jnp.isfinite(value)) & jnp.all(jnp.abs(value) <= loss_limit)
    for leaf in jax.tree_util.tree_leaves(params):
        ok &= jnp.all(jnp.isfinite(leaf))
    return ok


def guard(step: Callable, loss_limit: float) -> Callable:
    """Wrap `step(state, *args) -> (new_state, metrics)` so a bad update keeps `state`.

    The returned metrics gain `finite` (1.0 applied, 0.0 rejected)."""

    def guarded(state, *args):
        new_state, metrics = step(state, *args)
        ok = update_is_finite(metrics, new_state.params, loss_limit)
        kept = jax.tree_util.tree_map(lambda new, old: jnp.where(ok, new, old), new_state, state)
        return kept, dict(metrics, **{FINITE_KEY: ok.astype(jnp.float32)})

    return guarded


class GuardedRunner(Runner):
    """`train.Runner` whose iterations go through `guard` (fused chunks and the host-judge path)."""

    def __init__(self, config: Config):
        super().__init__(config)
        t = self.trainer
        self._guarded_iteration = guard(t.iteration, config.loss_limit)
        self.learn = jax.jit(jax.vmap(guard(t.learn, config.loss_limit)), donate_argnums=0)

    def run_iterations(self, state, n: int):
        t = self.trainer
        if t.host_judge:
            return super().run_iterations(state, n)
        if n not in self._chunks:
            body = lambda s: jax.lax.scan(lambda c, _: self._guarded_iteration(c), s, None, length=n)  # noqa: E731
            self._chunks[n] = jax.jit(jax.vmap(body), donate_argnums=0)
        return self._chunks[n](state)


# -- run directories -----------------------------------------------------------------------------

ENV_PHYSICS_KEY = "env_physics"  # config.json: the physics backend the run used (MaMuJoCo)


def run_record(config: Config, env) -> Dict[str, Any]:
    """config.json's contents: the Config, and what its defaults resolved to on this machine
    (`env_physics`: "native" or the MJX preset that `physics="auto"` picked)."""
    return {**config.to_dict(), ENV_PHYSICS_KEY: getattr(env, "physics", None)}


def config_of(run_dir: Path) -> Config:
    """The Config a run directory was started with (from its config.json)."""
    path = Path(run_dir) / CONFIG_FILE
    if not path.exists():
        raise ResumeError(f"{run_dir} has no {CONFIG_FILE}; is it a run directory?")
    saved = json.loads(path.read_text())
    init_fields = {f for f, v in Config.__dataclass_fields__.items() if v.init}
    options = dict(saved.get("env_options", {}))
    if saved.get(ENV_PHYSICS_KEY) and "physics" not in options:
        options["physics"] = saved[ENV_PHYSICS_KEY]  # a resumed run keeps the engine it began on
    saved["env_options"] = tuple(sorted(options.items()))
    return Config(**{k: v for k, v in saved.items() if k in init_fields})


def _read_rows(path: Path, upto: int) -> List[Dict[str, Any]]:
    """metrics.jsonl rows with iteration <= upto (a torn last line is dropped)."""
    rows = []
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            if row.get("iteration", 0) <= upto:
                rows.append(row)
    return rows


def _rewrite_rows(path: Path, rows: List[Dict[str, Any]]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in rows))
    tmp.replace(path)


def _row(metrics: Dict[str, np.ndarray], j: int, it: int, steps_per_iter: int, time_s: float):
    """One metrics.jsonl row: seed means of iteration column `j`, plus per-seed returns."""
    row = {"iteration": it, "env_steps": it * steps_per_iter, "time_s": round(time_s, 2)}
    for name, arr in metrics.items():
        col = np.asarray(arr[:, j], np.float64)
        row[name] = _to_json(np.nanmean(col)) if np.any(~np.isnan(col)) else None
    row[RETURN_KEY + "_per_seed"] = [_to_json(x) for x in metrics[RETURN_KEY][:, j]]
    return row


def _bad_update_message(metrics, j: int, it: int, limit: float, ckpt: Checkpointer) -> str:
    bad_seeds = [int(s) for s in np.nonzero(metrics[FINITE_KEY][:, j] < 0.5)[0]]
    s = bad_seeds[0]
    losses = {k: float(v[s, j]) for k, v in metrics.items() if LOSS_MARK in k}
    offending = {k: v for k, v in losses.items() if not np.isfinite(v) or abs(v) > limit}
    shown = offending or losses
    last = ckpt.latest_step()
    where = f"{ckpt.directory / str(last)}" if last is not None else "none written yet"
    what = ", ".join(f"{k}={v:.4g}" for k, v in shown.items())
    extra = "" if offending else " (the losses are finite: the new parameters were not)"
    return (f"non-finite or exploding loss at iteration {it} (seeds {bad_seeds}): {what}{extra}; "
            f"limit |loss| <= {limit:g}. The update was not applied and the run stopped; "
            f"last good checkpoint: {where}.")


class _TensorBoard:
    """Scalars to `<run_dir>/tb` (tensorboardX), one point per iteration at its env-step count."""

    def __init__(self, directory: Path, purge_step: Optional[int]):
        from tensorboardX import SummaryWriter

        self.writer = SummaryWriter(str(directory), purge_step=purge_step)

    def write(self, row: Dict[str, Any]) -> None:
        step = row["env_steps"]
        for name, value in row.items():
            if isinstance(value, (int, float)) and name not in ("iteration", "env_steps"):
                self.writer.add_scalar(name, value, step)

    def close(self) -> None:
        self.writer.flush()
        self.writer.close()


def _chunk_length(config: Config, done: int) -> int:
    """Iterations of the next chunk: at most CHUNK_ITERS, ending on a CKPT_EVERY boundary."""
    to_ckpt = config.ckpt_every - done % config.ckpt_every
    return min(config.chunk_iters, config.num_iterations - done, to_ckpt)


def default_mesh(num_seeds: int):
    """A seed mesh over this process's devices: all of them when they divide `num_seeds`,
    else the largest count that does (e.g. SEEDS=1 uses one device)."""
    devices = jax.local_devices()
    return parallel.seed_mesh(devices[:math.gcd(num_seeds, len(devices))])


def _place(state, sharding):
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, sharding), state)


def run(config: Config, run_dir: Optional[Path] = None, progress: bool = True, resume: bool = False,
        on_chunk: Optional[Callable[[Any, int], None]] = None, mesh=None,
        runner: Optional[GuardedRunner] = None) -> Dict[str, Any]:
    """Train `config.seeds` seeds (sharded over `mesh`, default every device) in chunks.

    Writes `<run_dir>/{config.json, metrics.jsonl, tb/, checkpoints/, summary.json}`.
    `on_chunk(state, iteration)` runs after each chunk. With `resume=True` the run continues
    from the newest checkpoint in `run_dir`. `runner`: a `GuardedRunner` of an equal config whose
    compiled chunks are reused (e.g. a run and its resumption in one process). Raises
    `NonFiniteLoss` on a bad update.
    """
    from tqdm import tqdm

    run_dir = Path(run_dir) if run_dir is not None else run_dir_for(config)
    run_dir.mkdir(parents=True, exist_ok=True)
    mesh = mesh or default_mesh(config.seeds)
    parallel.check_divisible(config.seeds, mesh.devices.size)
    sharding = parallel.seed_sharding(mesh)
    if runner is not None and runner.config != config:
        raise ValueError("run(runner=...) needs a runner built from the same config")
    runner = runner or GuardedRunner(config)
    state = runner.init(jax.device_put(runner.keys(), sharding))
    ckpt = Checkpointer(run_dir / CKPT_DIR, keep=config.ckpt_keep)
    metrics_path = run_dir / METRICS_FILE
    done, time_offset = 0, 0.0
    if resume:
        restored = ckpt.restore_latest(like=state)
        if restored is None:
            raise ResumeError(f"{run_dir / CKPT_DIR} holds no checkpoint to resume from.")
        host_state, meta = restored
        state = _place(jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(state),
                                                    jax.tree_util.tree_leaves(host_state)), sharding)
        done = int(meta["iteration"])
        rows = _read_rows(metrics_path, done)
        _rewrite_rows(metrics_path, rows)
        time_offset = rows[-1]["time_s"] if rows else 0.0
    else:
        rows = []
        write_json_atomic(run_dir / CONFIG_FILE, run_record(config, runner.trainer.env))
        metrics_path.write_text("")
    curve = [(r["env_steps"], r[RETURN_KEY]) for r in rows if r.get(RETURN_KEY) is not None]
    steps_per_iter = config.batch_size
    tb = _TensorBoard(run_dir / TB_DIR, purge_step=done * steps_per_iter + 1 if resume else None)
    bar = tqdm(total=config.num_iterations * steps_per_iter, initial=done * steps_per_iter,
               unit="step", unit_scale=True, disable=not progress, desc=f"{config.env} {config.algo}")
    start = time.time()
    try:
        with open(metrics_path, "a") as log:
            while done < config.num_iterations:
                n = _chunk_length(config, done)
                state, metrics = runner.run_iterations(state, n)
                metrics = jax.device_get(metrics)
                for j in range(n):
                    it = done + j + 1
                    row = _row(metrics, j, it, steps_per_iter, time_offset + time.time() - start)
                    log.write(json.dumps(row) + "\n")
                    tb.write(row)
                    if np.any(metrics[FINITE_KEY][:, j] < 0.5):
                        log.flush()
                        raise NonFiniteLoss(_bad_update_message(metrics, j, it, config.loss_limit, ckpt))
                    if row[RETURN_KEY] is not None:
                        curve.append((row["env_steps"], row[RETURN_KEY]))
                log.flush()
                done += n
                if done % config.ckpt_every == 0 or done == config.num_iterations:
                    ckpt.save(done, state, meta={"iteration": done, "config": config.to_dict()})
                    save_actor(run_dir, state.params.actor, done)   # for imap_jax.load_policy
                bar.update(n * steps_per_iter)
                bar.set_postfix(ret=f"{curve[-1][1]:.1f}" if curve else "n/a")
                if on_chunk is not None:
                    on_chunk(state, done)
    finally:
        bar.close()
        tb.close()
        ckpt.close()
    wall = time_offset + time.time() - start
    summary = {
        "env": config.env, "algo": config.algo, "seeds": config.seeds,
        "iterations": done, "env_steps_per_seed": done * steps_per_iter,
        "final_return": curve[-1][1] if curve else None, "wall_s": round(wall, 1),
        "env_steps_per_s": round(done * steps_per_iter * config.seeds / max(wall, 1e-9), 1),
        "devices": int(mesh.devices.size), "curve": curve, "run_dir": str(run_dir),
    }
    write_json_atomic(run_dir / "summary.json", summary)
    return summary


# -- command line (train / sweep) ------------------------------------------------------------------

RESUME_KEY = "resume"


def split_resume(overrides: List[str]) -> Tuple[Optional[str], List[str]]:
    """Pull `RESUME=<run dir>` out of the overrides: `-> (run dir or None, the rest)`."""
    resume, rest = None, []
    for arg in overrides:
        key, _, value = arg.partition("=")
        if key.strip().lower() == RESUME_KEY:
            resume = value.strip()
        else:
            rest.append(arg)
    return resume, rest


def main(overrides: List[str]) -> int:
    """`train`/`sweep` from the CLI: parse, run (or resume), print the summary; exit codes
    0 ok, 1 stopped on a non-finite loss, 2 bad configuration or run directory."""
    import sys

    from imap_jax.config import ConfigError, parse_overrides

    resume_dir, overrides = split_resume(overrides)
    try:
        if resume_dir:
            if overrides:
                raise ConfigError(f"RESUME continues a run with its saved config; drop {' '.join(overrides)}.")
            config, run_dir = config_of(Path(resume_dir)), Path(resume_dir)
        else:
            config, run_dir = parse_overrides(overrides), None
        summary = run(config, run_dir, resume=bool(resume_dir))
    except (ConfigError, ResumeError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except NonFiniteLoss as err:
        print(f"stopped: {err}", file=sys.stderr)
        return 1
    print(json.dumps({k: v for k, v in summary.items() if k != "curve"}, indent=2))
    return 0


__all__ = ["run", "main", "guard", "GuardedRunner", "NonFiniteLoss", "ResumeError", "config_of",
           "split_resume", "update_is_finite", "Trainer"]
