"""Every variant of `imap_jax.algorithms.VARIANTS` (plus IMAP with the paper's literal local delta)
trained on one MaMuJoCo task and one combat scenario at a reduced budget; prints the ordering.

A regression smoke test, not a result: at this budget the ordering is noisy. Each (task, variant)
trains `--seeds` seeds vmapped in one jit (the host loop's `Runner`), then the final actors are
evaluated on `--eval-envs` fresh episodes (stochastic policy, one episode per env): the score is
the dense episode return on MaMuJoCo and the win rate (%) on the combat grid. The learning curve
is the training episode return (dense return of the episodes finished in each iteration).

    python -m experiments.baselines_smoke --out runs/baselines_smoke
    python -m experiments.report runs/baselines_smoke/results.json

Writes `results.json` in the format `experiments/report.py` reads.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Dict, List, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.core import ACTION_BOUND
from imap_jax import Runner, VARIANTS, parse_overrides

DEFAULT_ENVS = ("halfcheetah_2x3", "protoss_5_vs_5")
# runs that are a variant plus config overrides (not a separate Variant record)
EXTRA_RUNS: Dict[str, Tuple[str, Tuple[str, ...]]] = {
    "imap_paper_delta": ("imap", ("LOCAL_DELTA=paper",)),
}
# the reduced budget, per env family (KEY=value overrides for the trainer's Config)
BUDGET: Dict[str, Tuple[str, ...]] = {
    "continuous": ("NUM_ENVS=16", "ROLLOUT_LEN=100", "ENV_EPISODE_LENGTH=100", "MINIBATCH_SIZE=400",
                   "EPOCHS=5", "HIDDEN=64", "RM_HIDDEN=64", "RM_STEPS=4", "RM_PAIRS=8"),
    "combat": ("NUM_ENVS=16", "ROLLOUT_LEN=100", "MINIBATCH_SIZE=400", "EPOCHS=5", "HIDDEN=64",
               "RM_HIDDEN=64", "RM_STEPS=4", "RM_PAIRS=8"),
}


# per-iteration training metrics kept in each row (when the variant logs them)
DIAGNOSTICS = ("rm/valid_pairs", "rm/pref_acc")


def run_names() -> List[str]:
    """Every registered variant, then the extra runs."""
    return list(VARIANTS) + list(EXTRA_RUNS)


def overrides_for(run: str, env: str, total_steps: int, seeds: int, family: str,
                  extra: Sequence[str]) -> List[str]:
    algo, more = EXTRA_RUNS.get(run, (run, ()))
    return ([f"ENV={env}", f"ALGO={algo}", f"TOTAL_STEPS={total_steps}", f"SEEDS={seeds}"]
            + list(BUDGET[family]) + list(more) + list(extra))


def make_evaluate(env, policy, num_envs: int):
    """`evaluate(actor_params, key) -> (mean return [], win rate [])` over the first episode of
    each of `num_envs` envs (every env ends one within `episode_length` steps)."""

    def evaluate(actor_params, key):
        key_reset, key_steps = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(key_reset, num_envs))

        def step(es, key_t):
            keys = jax.random.split(key_t, num_envs)
            action, _ = jax.vmap(policy.sample, in_axes=(None, 0, 0, 0))(
                actor_params, es.obs, es.avail_actions, keys)
            if not env.discrete:
                action = jnp.clip(action, -ACTION_BOUND, ACTION_BOUND)
            ns = jax.vmap(env.step)(es, action)
            won = ns.metrics.get("won", jnp.zeros_like(ns.metrics["episode_return"]))
            return ns, (ns.done, ns.metrics["episode_return"], won)

        _, (done, ret, won) = jax.lax.scan(step, state, jax.random.split(key_steps, env.episode_length))
        first = jnp.logical_and(done, jnp.cumsum(done.astype(jnp.int32), axis=0) == 1)
        count = jnp.maximum(jnp.sum(first), 1)
        return jnp.sum(jnp.where(first, ret, 0.0)) / count, jnp.sum(jnp.where(first, won, 0.0)) / count

    return evaluate


def forward_fill(curve: np.ndarray) -> np.ndarray:
    """Replace NaNs (iterations where no episode finished) by the last value seen; leading NaNs
    by the first value. `[n] -> [n]`."""
    out = np.array(curve, np.float64)
    valid = ~np.isnan(out)
    if not valid.any():
        return np.zeros_like(out)
    idx = np.where(valid, np.arange(len(out)), 0)
    np.maximum.accumulate(idx, out=idx)
    out = out[idx]
    out[: np.argmax(valid)] = out[np.argmax(valid)]
    return out


def train_one(run: str, env_name: str, args, evaluators: Dict) -> List[Dict]:
    """Train every seed of one (task, run) and evaluate; `-> one report row per seed`."""
    cfg = parse_overrides(overrides_for(run, env_name, args.total_steps, args.seeds,
                                        _family(env_name), args.set))
    runner = Runner(cfg)
    start = time.time()
    state = runner.init(runner.keys())
    state, metrics = runner.run_iterations(state, cfg.num_iterations)
    metrics = jax.device_get(metrics)
    if env_name not in evaluators:   # one compiled evaluation per task, shared by every variant
        evaluate = make_evaluate(runner.trainer.env, runner.trainer.policy, args.eval_envs)
        evaluators[env_name] = jax.jit(jax.vmap(evaluate))
    eval_keys = jax.random.split(jax.random.PRNGKey(args.eval_seed), cfg.seeds)
    ret, win = jax.device_get(evaluators[env_name](state.params.actor, eval_keys))
    wall = time.time() - start
    combat = cfg.family == "combat"
    steps = [int((i + 1) * cfg.batch_size) for i in range(cfg.num_iterations)]
    rows = []
    for seed in range(cfg.seeds):
        curve = forward_fill(metrics["train/episode_return"][seed])
        final = 100.0 * float(win[seed]) if combat else float(ret[seed])
        row = {"env": env_name, "algo": run, "seed": seed, "final": final,
               "eval_return": float(ret[seed]), "eval_win_rate": float(win[seed]),
               "steps": steps, "curve": [float(x) for x in curve], "wall_s": round(wall, 1)}
        for name in DIAGNOSTICS:   # reward-model health: labelled pairs per step, last accuracy
            if name in metrics:
                row[name] = [float(x) for x in metrics[name][seed]]
        rows.append(row)
    return rows


def _family(env_name: str) -> str:
    return parse_overrides([f"ENV={env_name}"]).family


def ordering(runs: Sequence[Dict]) -> Dict[str, List[Tuple[str, float, float, float]]]:
    """`{env: [(algo, mean final, std final, mean eval return)]}`, best first (ties in the final
    score, e.g. a 0% win rate everywhere, broken by the evaluation return)."""
    out: Dict[str, List[Tuple[str, float, float, float]]] = {}
    for env_name in dict.fromkeys(r["env"] for r in runs):
        per_algo: Dict[str, List[Tuple[float, float]]] = {}
        for r in runs:
            if r["env"] == env_name:
                per_algo.setdefault(r["algo"], []).append((r["final"], r.get("eval_return", r["final"])))
        rows = [(a, float(np.mean([f for f, _ in v])), float(np.std([f for f, _ in v])),
                 float(np.mean([e for _, e in v]))) for a, v in per_algo.items()]
        out[env_name] = sorted(rows, key=lambda x: (-x[1], -x[3]))
    return out


def machine() -> str:
    return (f"{os.cpu_count()}-core {platform.machine()} {jax.default_backend().upper()}, "
            f"python {platform.python_version()}, jax {jax.__version__}")


def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=list(DEFAULT_ENVS))
    parser.add_argument("--algos", nargs="+", default=None, help="default: every variant + extra runs")
    parser.add_argument("--total-steps", type=int, default=16_000, help="env steps per seed")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--eval-envs", type=int, default=16)
    parser.add_argument("--eval-seed", type=int, default=1234)
    parser.add_argument("--set", nargs="*", default=[], help="extra KEY=value overrides for every run")
    parser.add_argument("--out", default="runs/baselines_smoke")
    parser.add_argument("--merge", nargs="+", default=None, metavar="RESULTS_JSON",
                        help="combine results files of runs sharded over processes into OUT/results.json "
                             "and print the ordering (trains nothing)")
    return parser.parse_args(argv)


def merge(paths: Sequence[str]) -> Dict:
    """One results dict from several (e.g. one process per task); commands joined with ' ; '."""
    parts = [json.loads(Path(p).read_text()) for p in paths]
    merged = dict(parts[0], runs=[r for part in parts for r in part["runs"]])
    merged["command"] = " ; ".join(part["command"] for part in parts)
    budgets = [part["budget"] for part in parts]
    merged["budget"] = budgets[0] if all(b == budgets[0] for b in budgets) else budgets
    return merged


def print_ordering(results: Dict, out: Path) -> None:
    print(f"\nordering (best first; MaMuJoCo: eval return; combat: win rate %, then eval return) "
          f"on {results['machine']}:")
    for env_name, rows in ordering(results["runs"]).items():
        print(f"  {env_name}:")
        for rank, (algo, mean, std, ret) in enumerate(rows, 1):
            print(f"    {rank}. {algo:18s} {mean:9.2f} +- {std:7.2f}   (eval return {ret:9.2f})")
    print(f"\nwrote {out / 'results.json'}; tables/plots: python -m experiments.report {out / 'results.json'}")


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    names = args.algos or run_names()
    unknown = [n for n in names if n not in run_names()]
    if unknown:
        print(f"unknown runs {unknown}; choose from {run_names()}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.merge:
        results = merge(args.merge)
        (out / "results.json").write_text(json.dumps(results, indent=1))
        print_ordering(results, out)
        return 0
    command = "python -m experiments.baselines_smoke " + " ".join(argv if argv is not None else sys.argv[1:])
    results = {"experiment": "baselines_smoke", "machine": machine(), "command": command.strip(),
               "budget": {"total_steps": args.total_steps, "seeds": args.seeds, "eval_envs": args.eval_envs,
                          "per_family": {k: list(v) for k, v in BUDGET.items()}, "extra": args.set},
               "runs": []}
    evaluators: Dict = {}
    for env_name in args.envs:
        for name in names:
            rows = train_one(name, env_name, args, evaluators)
            results["runs"].extend(rows)
            finals = [r["final"] for r in rows]
            pairs = [np.mean(r["rm/valid_pairs"]) for r in rows if "rm/valid_pairs" in r]
            labelled = f", {np.mean(pairs):.1f} valid pairs/step" if pairs else ""
            print(f"{env_name:18s} {name:18s} final {np.mean(finals):9.2f} +- {np.std(finals):7.2f} "
                  f"({rows[0]['wall_s']:.0f} s incl. compile{labelled})", flush=True)
            (out / "results.json").write_text(json.dumps(results, indent=1))
    print_ordering(results, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
