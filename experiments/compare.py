"""How sure is an ordering? The difference of two entries' mean final scores with a bootstrap CI,
and how many seeds the CI would need to exclude zero.

    python -m experiments.compare RESULTS.json [MORE.json ...] --ref imap [--metric final|absolute] [--md OUT.md]

For every task and every entry other than `--ref` (each must be in the files with at least two
seeds): `diff = mean(entry) - mean(ref)` over the seeds, its 95% CI from a bootstrap that
resamples the seeds of each entry independently (10,000 resamples, seeded; the seeds of two
entries are different training runs, so no pairing is assumed), whether the CI excludes 0, and
`seeds_needed`: the seeds per entry at which a normal-approximation 95% CI of the observed
difference, with the observed per-seed spreads, would exclude 0 (`ceil(1.96^2 (s_a^2 + s_b^2) /
diff^2)`; a planning figure, not a test). Several files are joined (later (task, entry) replaces
earlier), e.g. an experiment's own results and the table an entry is compared with.

`--metric absolute` compares each seed's best policy re-evaluated on 10x the episodes (the
`absolute_returns` / `absolute_won` fields), instead of the last evaluation.
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from experiments import report
from experiments.run import replace_entries

Z95 = 1.959964
RESAMPLES = 10_000


def bootstrap_diff_ci(a: np.ndarray, b: np.ndarray, reps: int = RESAMPLES, seed: int = 0,
                      level: float = 0.95) -> tuple:
    """`mean(a) - mean(b)` and its percentile-bootstrap CI, each of `a [n_a]`, `b [n_b]` resampled
    on its own: `-> (diff, lo, hi)`."""
    rng = np.random.default_rng(seed)
    ia = rng.integers(0, len(a), size=(reps, len(a)))
    ib = rng.integers(0, len(b), size=(reps, len(b)))
    diffs = a[ia].mean(axis=1) - b[ib].mean(axis=1)
    tail = 100.0 * (1.0 - level) / 2.0
    lo, hi = np.percentile(diffs, [tail, 100.0 - tail])
    return float(a.mean() - b.mean()), float(lo), float(hi)


def seeds_needed(a: np.ndarray, b: np.ndarray) -> Optional[int]:
    """Seeds per entry for a normal 95% CI of the observed difference to exclude 0; None when the
    means are equal."""
    diff = a.mean() - b.mean()
    if diff == 0:
        return None
    spread = np.var(a, ddof=1) + np.var(b, ddof=1)
    return max(2, math.ceil(Z95 ** 2 * spread / diff ** 2))


def scores(runs: Sequence[Dict[str, object]], metric: str) -> Dict[tuple, np.ndarray]:
    """`{(entry, task): [seeds]}` of the last evaluation (`final`) or of the best policy's
    re-evaluation (`absolute`: mean of `absolute_returns`, or % won of `absolute_won`)."""
    if metric == "final":
        return report.final_scores(runs)
    grouped: Dict[tuple, List[tuple]] = {}
    for run in runs:
        if "absolute_won" in run:
            value = 100.0 * float(np.mean(run["absolute_won"]))
        elif "absolute_returns" in run:
            value = float(np.mean(run["absolute_returns"]))
        else:
            raise SystemExit(f"{run['env']} {run['algo']} seed {run['seed']} has no absolute metric; "
                             f"use --metric final.")
        grouped.setdefault((str(run["algo"]), str(run["env"])), []).append((int(run["seed"]), value))
    return {k: np.array([v for _, v in sorted(rows)]) for k, rows in grouped.items()}


def compare(runs: Sequence[Dict[str, object]], ref: str, metric: str = "final") -> List[Dict[str, object]]:
    """One row per (task, entry != ref) that has `ref` on its task, in the runs' order."""
    table = scores(runs, metric)
    rows = []
    for (algo, env), values in table.items():
        base = table.get((ref, env))
        if algo == ref or base is None:
            continue
        if len(values) < 2 or len(base) < 2:
            raise SystemExit(f"{env}: {algo} and {ref} need at least two seeds each to compare.")
        diff, lo, hi = bootstrap_diff_ci(values, base)
        rows.append({"task": env, "entry": algo, "ref": ref, "n": len(values), "n_ref": len(base),
                     "mean": float(values.mean()), "mean_ref": float(base.mean()),
                     "diff": diff, "lo": lo, "hi": hi, "decided": bool(lo > 0 or hi < 0),
                     "seeds_needed": seeds_needed(values, base)})
    return rows


def markdown(rows: Sequence[Dict[str, object]], digits: int = 1) -> str:
    f = lambda x: f"{x:,.{digits}f}"  # noqa: E731
    lines = ["| task | entry | seeds | mean | ref mean | diff | 95% CI | CI excludes 0 | seeds needed |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['task']} | {r['entry']} - {r['ref']} | {r['n']} / {r['n_ref']} | {f(r['mean'])} | "
                     f"{f(r['mean_ref'])} | {f(r['diff'])} | [{f(r['lo'])}, {f(r['hi'])}] | "
                     f"{'yes' if r['decided'] else 'no'} | {r['seeds_needed'] or '-'} |")
    return "\n".join(lines) + "\n"


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("results", nargs="+", type=Path)
    parser.add_argument("--ref", required=True, help="the entry every other one is compared with")
    parser.add_argument("--metric", choices=("final", "absolute"), default="final")
    parser.add_argument("--md", type=Path, help="also write the table to this file")
    args = parser.parse_args(argv)
    runs: List[Dict[str, object]] = []
    for path in args.results:
        runs = replace_entries(runs, report.load(path)["runs"])
    rows = compare(runs, args.ref, args.metric)
    if not rows:
        print(f"no entry shares a task with {args.ref}")
        return 2
    text = markdown(rows)
    print(text, end="")
    if args.md:
        args.md.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
