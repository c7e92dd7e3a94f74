"""Training curves of finished runs in one figure: the per-iteration training return (mean over
seeds), smoothed over a window of iterations, against env steps.

    python -m experiments.learning_curves OUT=docs/combat_learnability.png WINDOW=100 RUN_DIR [RUN_DIR ...]

Each RUN_DIR is a `make train` run folder (its `metrics.jsonl` and `config.json`); the legend names
its env and algo, plus the win rate or return of `eval.json` when `make eval RUN=...` wrote one.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import List, Sequence

import numpy as np

from imap_jax import CONFIG_FILE, EVAL_FILE, METRICS_FILE, RETURN_KEY, key_value, read_jsonl

OPTIONS = ("out", "window")


def smoothed(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over the last `window` finite values at every index (`[K] -> [K]`)."""
    out = np.full(values.shape, np.nan)
    for i in range(len(values)):
        chunk = values[max(0, i - window + 1):i + 1]
        if np.isfinite(chunk).any():
            out[i] = np.nanmean(chunk)
    return out


def curve(run_dir: Path):
    """`-> (env_steps [K], training return [K])` from a run's metrics.jsonl (NaN where no episode ended)."""
    rows = read_jsonl(run_dir / METRICS_FILE)
    steps = np.array([r["env_steps"] for r in rows], float)
    ret = np.array([np.nan if r.get(RETURN_KEY) is None else r[RETURN_KEY] for r in rows], float)
    return steps, ret


def label(run_dir: Path) -> str:
    cfg = json.loads((run_dir / CONFIG_FILE).read_text())
    cfg = cfg.get("config", cfg)
    text = f"{cfg.get('env', run_dir.name)} {cfg.get('algo', '')}".strip()
    ev = run_dir / EVAL_FILE
    if ev.exists():
        result = json.loads(ev.read_text())
        if "win_rate" in result:
            text += f" (won {result['win_rate']:.1f}% of {result.get('episodes_per_seed', '?')})"
        elif "mean_return" in result:
            text += f" (eval return {result['mean_return']:.1f})"
    return text


def main(argv: Sequence[str]) -> int:
    is_option = lambda a: "=" in a and key_value(a)[0] in OPTIONS  # noqa: E731
    opts = dict(key_value(a) for a in argv if is_option(a))
    runs: List[Path] = [Path(a) for a in argv if not is_option(a)]
    if not runs:
        print(__doc__)
        return 2
    missing = [str(r) for r in runs if not (r / METRICS_FILE).exists()]
    if missing:
        print(f"error: no {METRICS_FILE} in {', '.join(missing)}", file=sys.stderr)
        return 2
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    window = int(opts.get("window", 100))
    fig, ax = plt.subplots(figsize=(7, 4))
    for run in runs:
        steps, ret = curve(run)
        ax.plot(steps / 1e6, smoothed(ret, window), label=label(run))
    ax.set_xlabel("env steps (millions)")
    ax.set_ylabel(f"training return (mean of {window} iterations)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    out = Path(opts.get("out", "learning_curves.png"))
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
