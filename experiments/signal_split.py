"""Where does a sparse-reward policy move? A run's PPO iterations split by whether any episode ended.

    python -m experiments.signal_split <run dir> [OUT=<png>] [MD=<md>]

With rewards only at an episode's last step and every env in lock step (1000-step episodes,
128-step rollouts), most iterations hold no reward at all: their advantages are the critic's own
bootstrapping noise, which `ADV_NORM=joint` scales to unit std like any other batch. This reads a
trainer run's `metrics.jsonl` (`train/episodes` > 0 marks an iteration in which some episode
ended) and reports, for the two kinds of iteration, the mean of the update's statistics
(`adv/raw_std`, `ppo/approx_kl`, ...) and the summed change of the policy's statistics
(`policy/action_abs`, `policy/mean_sat`, `ppo/entropy`, ...) over the iterations of each kind, the
change across iteration i being `x[i] - x[i-1]` (x measured on iteration i's rollout, i.e. before
its update: the change is the effect of update i-1). So "which updates moved the policy there" is
answered from the logged numbers alone.
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Dict, Sequence

import numpy as np

from experiments.seed_curves import load_rows
from imap_jax import key_value

UPDATE_KEYS = ("adv/raw_std", "ppo/approx_kl", "ppo/clip_frac", "ppo/grad_norm", "ppo/value_loss")
POLICY_KEYS = ("policy/action_abs", "policy/mean_sat", "policy/action_sat", "policy/std", "ppo/entropy")


def episode_ended(rows: Sequence[Dict]) -> np.ndarray:
    """`[len(rows)]` bool: some episode ended in that iteration's rollout (`train/episodes` > 0)."""
    return np.array([float(r.get("train/episodes") or 0) > 0 for r in rows])


def split(rows: Sequence[Dict]) -> Dict:
    """`rows` (one dict per iteration, in order) -> {"iterations": n, "with_end": k,
    "update": {key: (mean over iterations with an end, mean over those without)},
    "moved": {key: (summed change after updates of iterations with an end, ... without)}}.
    Keys a run did not log are left out."""
    ended = episode_ended(rows)
    out: Dict = {"iterations": len(rows), "with_end": int(ended.sum()), "update": {}, "moved": {}}
    for key in UPDATE_KEYS:
        if all(r.get(key) is not None for r in rows):
            v = np.array([r[key] for r in rows], dtype=float)
            out["update"][key] = (float(v[ended].mean()) if ended.any() else float("nan"),
                                  float(v[~ended].mean()) if (~ended).any() else float("nan"))
    for key in POLICY_KEYS:
        if all(r.get(key) is not None for r in rows):
            d = np.diff(np.array([r[key] for r in rows], dtype=float))
            by = ended[:-1]           # d[i] = x[i+1] - x[i]: the effect of update i
            out["moved"][key] = (float(d[by].sum()), float(d[~by].sum()))
    return out


def markdown(result: Dict, run_dir: str) -> str:
    k, n = result["with_end"], result["iterations"]
    lines = [f"`{run_dir}`: {n} iterations, {k} with an episode end, {n - k} without.", "",
             "| update statistic (mean) | iterations with an end | without |", "|---|---|---|"]
    lines += [f"| {key} | {a:.4g} | {b:.4g} |" for key, (a, b) in result["update"].items()]
    lines += ["", "| policy statistic (summed change over the updates of) | iterations with an end | without |",
              "|---|---|---|"]
    lines += [f"| {key} | {a:+.4g} | {b:+.4g} |" for key, (a, b) in result["moved"].items()]
    return "\n".join(lines) + "\n"


def plot(rows: Sequence[Dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.array([r["env_steps"] for r in rows], dtype=float) / 1e6
    ended = episode_ended(rows)
    keys = [k for k in ("adv/raw_std", "policy/action_abs", "policy/mean_sat", "ppo/entropy")
            if all(r.get(k) is not None for r in rows)]
    fig, axes = plt.subplots(1, len(keys), figsize=(3.6 * len(keys), 3.0))
    for ax, key in zip(np.atleast_1d(axes), keys):
        v = np.array([r[key] for r in rows], dtype=float)
        ax.plot(steps, v, color="0.6", lw=1)
        ax.scatter(steps[ended], v[ended], s=12, color="C3", label="an episode ended", zorder=3)
        ax.scatter(steps[~ended], v[~ended], s=5, color="C0", label="no episode ended", zorder=2)
        if key == "adv/raw_std":
            ax.set_yscale("log")
        ax.set_title(key, fontsize=9)
        ax.set_xlabel("env steps (M)")
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: Sequence[str]) -> int:
    runs = [a for a in argv if "=" not in a]
    opts = dict(key_value(a) for a in argv if "=" in a)
    if len(runs) != 1:
        print(__doc__.splitlines()[2].strip(), file=sys.stderr)
        return 2
    rows = load_rows(Path(runs[0]))
    text = markdown(split(rows), runs[0])
    print(text, end="")
    if "md" in opts:
        Path(opts["md"]).write_text(text)
    if "out" in opts:
        plot(rows, Path(opts["out"]))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
