"""Are a run's evaluation swings the policy changing, or evaluation noise? Does a logged metric foretell them?

    python -m experiments.eval_swings <run dir> [FROM=2e6] [WINDOW=10] [SHUFFLES=2000] [JSON=<path>]

Reads a trainer run's `eval.jsonl` (per evaluation: `score [S]`, `return [S, E]`) and
`metrics.jsonl` (one row per iteration), and reports per seed, over the evaluations at or after
FROM env steps:

- `spread_within`: an evaluation's own noise, the std over its E episodes (mean over evaluations);
- `spread_between`: the std of the change of the score from one evaluation to the next. Much
  larger than `spread_within`: the policy itself moved between evaluations;
- per logged metric, the correlation `r` of its mean over the WINDOW iterations up to an
  evaluation with the change of the score to the next evaluation;
- `chance_max_r`: the 95th percentile of the largest |r| over all metrics when the changes are
  shuffled (SHUFFLES permutations, fixed seed): the size the largest correlation reaches by chance
  at this many changes and metrics. A metric whose |r| stays below it foretells nothing.

A metric is read from `<key>_per_seed[s]` where the run logged one, else as the seed mean.
With JSON=, the numbers are also written there, so a sentence quoting them can be read back.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Dict, Sequence

import numpy as np

SKIP = ("iteration", "env_steps", "time_s")


def metric_windows(rows: Sequence[Dict], iterations: Sequence[int], seed: int, window: int) -> Dict[str, np.ndarray]:
    """`{key: [N]}`: each scalar metric's mean over the `window` iterations up to each of the N
    `iterations` (NaN where none of them logged it). Per-seed columns are read at `seed`."""
    by_it = {r["iteration"]: r for r in rows}
    keys = sorted({k for r in rows for k, v in r.items()
                   if k not in SKIP and not k.endswith("_per_seed") and (v is None or isinstance(v, (int, float)))})

    def value(r: Dict, k: str) -> float:
        v = r[k + "_per_seed"][seed] if k + "_per_seed" in r else r.get(k)
        return np.nan if v is None else float(v)

    out = {}
    for k in keys:
        vals = []
        for i in iterations:
            w = [value(by_it[j], k) for j in range(i - window + 1, i + 1) if j in by_it]
            w = [x for x in w if not np.isnan(x)]
            vals.append(np.mean(w) if w else np.nan)
        out[k] = np.array(vals)
    return out


def _corr(x: np.ndarray, y: np.ndarray) -> float:
    ok = ~np.isnan(x)
    if ok.sum() < 3 or np.std(x[ok]) == 0 or np.std(y[ok]) == 0:
        return float("nan")
    return float(np.corrcoef(x[ok], y[ok])[0, 1])


def _chance_max_r(X: Sequence[np.ndarray], change: np.ndarray, shuffles: int) -> float:
    """95th percentile over `shuffles` permutations of `change [C]` (fixed seed) of the largest |r|
    of any metric `x [C]` in `X` (NaN where unlogged) with the permuted changes. Each metric is
    standardised once; the permutations are correlated with it in one product `[P, C'] @ [C']`."""
    rng = np.random.default_rng(0)
    perms = np.stack([rng.permutation(change) for _ in range(shuffles)])           # [P, C]
    best = np.zeros(shuffles)
    for x in X:
        ok = ~np.isnan(x)
        zx = (x[ok] - x[ok].mean()) / x[ok].std()
        p = perms[:, ok]
        sd = p.std(axis=1)
        r = (p - p.mean(axis=1, keepdims=True)) @ zx / (ok.sum() * np.where(sd > 0, sd, np.nan))
        best = np.fmax(best, np.abs(r))
    return float(np.percentile(best, 95))


def swings(evals: Sequence[Dict], rows: Sequence[Dict], seed: int = 0, start: float = 2e6, window: int = 10,
           shuffles: int = 2000) -> Dict:
    """One seed's swing statistics over the evaluations at or after `start` env steps (see the module doc)."""
    ev = [e for e in evals if e["env_steps"] >= start]
    if len(ev) < 4:
        raise ValueError(f"{len(ev)} evaluations at or after {start:g} env steps; need at least 4")
    score = np.array([e["score"][seed] for e in ev], dtype=float)
    returns = np.array([e["return"][seed] for e in ev], dtype=float)          # [N, E]
    change = np.diff(score)                                                   # [N-1]
    windows = metric_windows(rows, [e["iteration"] for e in ev], seed, window)
    corr = {k: _corr(x[:-1], change) for k, x in windows.items()}
    corr = {k: r for k, r in corr.items() if not np.isnan(r)}
    X = [windows[k][:-1] for k in corr]
    ranked = sorted(corr.items(), key=lambda kv: -abs(kv[1]))
    return {
        "seed": seed, "from_steps": start, "evaluations": len(ev), "changes": len(change),
        "episodes_per_eval": int(returns.shape[1]),
        "score_min": float(score.min()), "score_max": float(score.max()),
        "step_of_min": int(ev[int(score.argmin())]["env_steps"]),
        "spread_within": float(returns.std(axis=1).mean()),
        "spread_between": float(change.std()),
        "metrics": len(corr),
        "chance_max_r": _chance_max_r(X, change, shuffles) if X else float("nan"),
        "correlations": dict(ranked),
    }


def main(argv: Sequence[str]) -> int:
    from imap_jax import read_jsonl, split_keys

    dirs = [Path(a) for a in argv if "=" not in a]
    opts, rest = split_keys([a for a in argv if "=" in a], ("from", "window", "shuffles", "json"))
    unknown = {a.split("=", 1)[0].strip() for a in rest}
    if len(dirs) != 1 or unknown:
        print(__doc__, file=sys.stderr)
        if unknown:
            print(f"unknown option(s): {', '.join(sorted(unknown))}", file=sys.stderr)
        return 2
    run = dirs[0]
    for name in ("eval.jsonl", "metrics.jsonl"):
        if not (run / name).is_file():
            print(f"{run}: no {name}: not a trainer run folder", file=sys.stderr)
            return 2
    evals, rows = read_jsonl(run / "eval.jsonl"), read_jsonl(run / "metrics.jsonl")
    results = []
    for s in range(len(evals[0]["score"])):
        r = swings(evals, rows, s, float(opts.get("from", 2e6)), int(opts.get("window", 10)), int(opts.get("shuffles", 2000)))
        results.append(r)
        top = ", ".join(f"{k} {v:+.2f}" for k, v in list(r["correlations"].items())[:3])
        print(f"seed {s}: {r['evaluations']} evaluations from {r['from_steps']:,.0f} steps, score "
              f"{r['score_min']:,.1f}..{r['score_max']:,.1f} (low at {r['step_of_min']:,}); an evaluation's "
              f"{r['episodes_per_eval']} episodes spread by {r['spread_within']:,.1f}, successive evaluations by "
              f"{r['spread_between']:,.1f}\n  largest |r| of {r['metrics']} metrics with the next change "
              f"({r['changes']} changes): {top}; chance (95% of the shuffled max): {r['chance_max_r']:.2f}")
    if "json" in opts:
        Path(opts["json"]).parent.mkdir(parents=True, exist_ok=True)
        Path(opts["json"]).write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
