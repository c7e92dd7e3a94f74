"""IMAP vs SparseMAPPO on halfcheetah_2x3 with sparse (episodic) rewards, at equal env steps.

The paper (Table: MaMuJoCo) reports 3853.6 (IMAP) vs 1824.3 (SparseMAPPO) at 10M steps. This
script runs a reduced budget that fits this machine; both algorithms get the same env steps,
networks, rollout and PPO settings and the same seeds (vmapped in one jit per algorithm). The
score is the dense episode return of the episodes finished during training (the true task
return; neither learner sees it: SparseMAPPO gets it only at the last step, IMAP only through
preferences between episodes).

    .venv/bin/python experiments/imap_vs_sparse_halfcheetah.py                 # reduced budget
    .venv/bin/python experiments/imap_vs_sparse_halfcheetah.py TOTAL_STEPS=2e6 SEEDS=3
    .venv/bin/python experiments/imap_vs_sparse_halfcheetah.py ALGOS=imap,sparse_mappo,dense_mappo

Any Config key overrides the reduced budget below. Extra keys: ALGOS (comma list). Prints both
curves (mean over seeds, every `chunk_iters` iterations) and a final table with each seed's score;
writes `runs/imap_vs_sparse_halfcheetah_<time>/` with each run's metrics, `results.json` (per-seed
finals included) and `curves.png` (every seed's curve, thin, and the mean, thick, per algorithm).
"""
from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from imap_jax import METRICS_FILE, parse_overrides, read_jsonl, run  # noqa: E402

# The reduced budget: 200-step episodes (the paper: 1000; ENV_EPISODE_LENGTH=1000 restores it) so
# that a few hundred thousand steps give about a thousand sparse returns and preference episodes
# per seed; smaller networks and 5 PPO epochs so that it runs in minutes on a 2-core CPU.
REDUCED_BUDGET = (
    "ENV=halfcheetah_2x3", "ENV_EPISODE_LENGTH=200", "SEEDS=2", "TOTAL_STEPS=256000", "NUM_ENVS=32",
    "ROLLOUT_LEN=100", "MINIBATCH_SIZE=800", "EPOCHS=5", "HIDDEN=64", "RM_HIDDEN=64", "RM_STEPS=4",
    "RM_PAIRS=8", "CHUNK_ITERS=10",
)
DEFAULT_ALGOS = ("imap", "sparse_mappo")
FINAL_FRACTION = 0.1  # score = mean return over the last 10% of the curve


def _final(curve):
    if not curve:
        return float("nan")
    tail = max(1, int(len(curve) * FINAL_FRACTION))
    return float(np.mean([r for _, r in curve[-tail:]]))


def per_seed(run_dir: Path):
    """`(env_steps [I], returns [I, seeds])` from a run's metrics.jsonl (NaN where none finished)."""
    rows = read_jsonl(run_dir / METRICS_FILE)
    steps = np.array([r["env_steps"] for r in rows])
    rets = np.array([[np.nan if x is None else x for x in r["train/episode_return_per_seed"]] for r in rows])
    return steps, rets


def seed_finals(rets: np.ndarray):
    """Each seed's score: mean return over the last FINAL_FRACTION of the iterations."""
    tail = max(1, int(len(rets) * FINAL_FRACTION))
    return [float(x) for x in np.nanmean(rets[-tail:], axis=0)]


def plot(out: Path, algos):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for i, algo in enumerate(algos):
        steps, rets = per_seed(out / algo)
        keep = np.all(np.isfinite(rets), axis=1)          # iterations in which episodes finished
        steps, rets = steps[keep], rets[keep]
        color = f"C{i}"
        for s in range(rets.shape[1]):
            ax.plot(steps, rets[:, s], color=color, alpha=0.3, lw=0.8)
        ax.plot(steps, rets.mean(axis=1), color=color, lw=2.2, label=f"{algo} (mean of {rets.shape[1]} seeds)")
    ax.set_xlabel("env steps per seed")
    ax.set_ylabel("dense episode return (training episodes)")
    ax.set_title("halfcheetah_2x3, sparse (episodic) reward")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=120)
    plt.close(fig)


def main(argv):
    algos = DEFAULT_ALGOS
    overrides = []
    for arg in argv:
        if arg.lower().startswith("algos="):
            algos = tuple(a.strip() for a in arg.split("=", 1)[1].split(",") if a.strip())
        else:
            overrides.append(arg)
    stamp = time.strftime("%Y%m%d_%H%M%S", time.gmtime())
    out = Path("runs") / f"imap_vs_sparse_halfcheetah_{stamp}"
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs; budget {' '.join(REDUCED_BUDGET)} {' '.join(overrides)}")
    results = {}
    for algo in algos:
        cfg = parse_overrides(list(REDUCED_BUDGET) + overrides + [f"ALGO={algo}"])
        summary = run(cfg, run_dir=out / algo, progress=True)
        results[algo] = summary
        print(f"{algo}: final return {_final(summary['curve']):.1f} after {summary['env_steps_per_seed']} "
              f"env steps per seed, {summary['wall_s']:.0f} s")
    print("\nlearning curves (dense episode return, mean over seeds):")
    print("env_steps  " + "  ".join(f"{a:>14}" for a in algos))
    curves = {a: dict(results[a]["curve"]) for a in algos}
    steps = sorted(set().union(*[set(c) for c in curves.values()]))
    stride = max(1, len(steps) // 20)
    for s in steps[::stride] + ([steps[-1]] if steps and steps[-1] not in steps[::stride] else []):
        print(f"{s:>9}  " + "  ".join(f"{curves[a].get(s, float('nan')):>14.1f}" for a in algos))
    print("\nfinal (mean of the last 10% of the curve; per seed: the last 10% of its iterations):")
    finals = {a: seed_finals(per_seed(out / a)[1]) for a in algos}
    for a in algos:
        print(f"  {a:>14}: {_final(results[a]['curve']):8.1f}   per seed {', '.join(f'{x:.1f}' for x in finals[a])}")
    (out / "results.json").write_text(json.dumps(
        {a: {"final": _final(r["curve"]), "final_per_seed": finals[a], **r} for a, r in results.items()}, indent=2))
    plot(out, algos)
    print(f"wrote {out / 'results.json'} and {out / 'curves.png'}")


if __name__ == "__main__":
    main(sys.argv[1:])
