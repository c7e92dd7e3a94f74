"""Command line: `python -m imap_jax train|sweep [KEY=value ...]` (behind `make train` / `make sweep`).

    python -m imap_jax train ENV=halfcheetah                 # IMAP on sparse rewards, 1 seed
    python -m imap_jax sweep ENV=halfcheetah SEEDS=5         # 5 seeds vmapped in one jit
    python -m imap_jax sweep ENV=halfcheetah SEEDS=3 LR=1e-4,3e-4 ENT_COEF=0,0.01   # 4 points x 3 seeds
    python -m imap_jax train ENV=toy_continuous ALGO=sparse_mappo TOTAL_STEPS=20000

Keys are Config fields in any case (see docs/trainer.md); `ENV_*` keys go to `envs.make`.
Each run writes `runs/<env>_<algo>_<timestamp>/{config.json, metrics.jsonl, summary.json}`.
"""
from __future__ import annotations

import json
import sys
from typing import List, Optional

from imap_jax.config import ConfigError, parse_overrides

USAGE = ("usage: python -m imap_jax train|sweep [KEY=value ...]   (e.g. ENV=halfcheetah SEEDS=5)\n"
         "       python -m imap_jax train RESUME=<run dir>   |   python -m imap_jax eval RUN=<run dir> EPISODES=10")
SWEEP_DEFAULT_SEEDS = 5


def main(argv: Optional[List[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(USAGE)
        return 0 if argv else 2
    command, overrides = argv[0], argv[1:]
    if command == "eval":
        from imap_jax.evaluate import main as evaluate_main

        return evaluate_main(overrides)
    if command not in ("train", "sweep"):
        print(f"unknown command {command!r}; {USAGE}", file=sys.stderr)
        return 2
    if command == "sweep" and not any(o.lower().startswith("seeds=") for o in overrides):
        overrides = overrides + [f"SEEDS={SWEEP_DEFAULT_SEEDS}"]
    if command == "sweep" and any("," in o.partition("=")[2] for o in overrides):
        from imap_jax import sweep   # a grid of hyperparameters x seeds in one compiled call

        return sweep.main(overrides)
    from imap_jax import host  # checkpoints, RESUME=<run dir>, NaN stop, TensorBoard (docs/runs.md)

    if host.split_resume(overrides)[0]:
        return host.main([o for o in overrides if not o.lower().startswith("seeds=")]
                         if command == "sweep" else overrides)
    try:
        config = parse_overrides(overrides)
    except ConfigError as err:
        print(f"config error: {err}", file=sys.stderr)
        return 2
    return host.main(overrides)
