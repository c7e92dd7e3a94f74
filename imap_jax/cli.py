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
from pathlib import Path
from typing import List, Optional, Tuple

from imap_jax.config import ConfigError, parse_overrides, split_keys

USAGE = ("usage: python -m imap_jax train|sweep [KEY=value ...]   (e.g. ENV=halfcheetah SEEDS=5)\n"
         "       python -m imap_jax train RESUME=<run dir>   |   python -m imap_jax eval RUN=<run dir> EPISODES=10")
SWEEP_DEFAULT_SEEDS = 5
RESUME_KEY = "resume"


def split_resume(overrides: List[str]) -> Tuple[Optional[str], List[str]]:
    """Pull `RESUME=<run dir>` out of the overrides: `-> (run dir or None, the rest)`."""
    own, rest = split_keys(overrides, (RESUME_KEY,))
    return own.get(RESUME_KEY) or None, rest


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
    try:
        resume_dir, overrides = split_resume(overrides)
    except ConfigError as err:
        print(f"config error: {err}", file=sys.stderr)
        return 2
    if command == "sweep" and not resume_dir and not split_keys(overrides, ("seeds",))[0]:
        overrides = overrides + [f"SEEDS={SWEEP_DEFAULT_SEEDS}"]
    if command == "sweep" and not resume_dir and any("," in o.partition("=")[2] for o in overrides):
        from imap_jax import sweep   # a grid of hyperparameters x seeds in one compiled call

        return sweep.main(overrides)
    return train(overrides, resume_dir)


def train(overrides: List[str], resume_dir: Optional[str] = None) -> int:
    """`train` (and a one-point `sweep`): parse the config once, run or resume it through the host
    loop (checkpoints, NaN stop, TensorBoard; docs/runs.md), print the summary. Exit codes 0 ok,
    1 stopped on a non-finite loss, 2 bad configuration or run directory."""
    from imap_jax import host
    from imap_jax.checkpoint import ResumeError, config_of

    try:
        if resume_dir:
            if overrides:
                raise ConfigError(f"RESUME continues a run with its saved config; drop {' '.join(overrides)}.")
            config, run_dir = config_of(Path(resume_dir)), Path(resume_dir)
        else:
            config, run_dir = parse_overrides(overrides), None
    except ConfigError as err:
        print(f"config error: {err}", file=sys.stderr)
        return 2
    except ResumeError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    try:
        summary = host.run(config, run_dir, resume=bool(resume_dir))
    except (ConfigError, ResumeError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except host.NonFiniteLoss as err:
        print(f"stopped: {err}", file=sys.stderr)
        return 1
    print(json.dumps({k: v for k, v in summary.items() if k != "curve"}, indent=2))
    return 0
