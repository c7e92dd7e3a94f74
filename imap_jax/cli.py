"""Command line: `python -m imap_jax train|sweep [KEY=value ...]` (behind `make train` / `make sweep`).

    python -m imap_jax train ENV=halfcheetah                 # IMAP on sparse rewards, 1 seed
    python -m imap_jax sweep ENV=halfcheetah SEEDS=5         # 5 seeds vmapped in one jit
    python -m imap_jax sweep ENV=halfcheetah SEEDS=3 LR=1e-4,3e-4 ENT_COEF=0,0.01   # 4 points x 3 seeds
    python -m imap_jax train ENV=toy_continuous ALGO=sparse_mappo TOTAL_STEPS=20000
    python -m imap_jax train ENV=halfcheetah SEEDS=8 COORDINATOR=10.0.0.1:1234 NUM_PROCESSES=2 PROCESS_ID=0   # and PROCESS_ID=1

Keys are Config fields in any case (see docs/trainer.md); `ENV_*` keys go to `envs.make`.
Each run writes `runs/<env>_<algo>_<timestamp>/{config.json, metrics.jsonl, summary.json}`;
`python -m imap_jax labels RUN=<run dir>` prints what its preference labels came to.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import List, Optional, Tuple

from imap_jax.config import ConfigError, parse_overrides, split_keys

USAGE = ("usage: python -m imap_jax train|sweep [KEY=value ...]   (e.g. ENV=halfcheetah SEEDS=5)\n"
         "       python -m imap_jax train RESUME=<run dir>   |   python -m imap_jax eval RUN=<run dir> EPISODES=10\n"
         "       python -m imap_jax labels RUN=<run dir>   (what its preference labels came to, as JSON)")
SWEEP_DEFAULT_SEEDS = 5
RESUME_KEY = "resume"
PROCESS_KEYS = ("coordinator", "num_processes", "process_id")   # multi-process runs


def split_resume(overrides: List[str]) -> Tuple[Optional[str], List[str]]:
    """Pull `RESUME=<run dir>` out of the overrides: `-> (run dir or None, the rest)`."""
    own, rest = split_keys(overrides, (RESUME_KEY,))
    return own.get(RESUME_KEY) or None, rest


def join_processes(overrides: List[str], command: str) -> List[str]:
    """`COORDINATOR=host:port NUM_PROCESSES=n PROCESS_ID=i` (all three, or `DISTRIBUTED=auto` to
    let JAX read them from a SLURM/MPI/TPU environment): join a multi-process run
    (`imap_jax.parallel.initialize`) whose processes share the seeds; returns the other overrides.
    They are no Config keys: the run (and its config.json) is the same in any number of processes."""
    own, rest = split_keys(overrides, PROCESS_KEYS + ("distributed",))
    if not own:
        return rest
    if command != "train" and any("," in o.partition("=")[2] for o in rest):
        raise ConfigError("a sweep grid runs in one process; drop COORDINATOR/NUM_PROCESSES/PROCESS_ID "
                          "or train one point per run.")
    given = [k for k in PROCESS_KEYS if k in own]
    if own.get("distributed", "auto").lower() != "auto" or (given and len(given) != len(PROCESS_KEYS)):
        raise ConfigError("a multi-process run needs COORDINATOR=host:port NUM_PROCESSES=n PROCESS_ID=i "
                          "(all three, the same address and count in every process) or DISTRIBUTED=auto.")
    try:
        count = int(own["num_processes"]) if given else None
        index = int(own["process_id"]) if given else None
    except ValueError:
        raise ConfigError(f"NUM_PROCESSES and PROCESS_ID are integers; got {own['num_processes']!r}, "
                          f"{own['process_id']!r}.") from None
    from imap_jax import parallel

    parallel.initialize(own.get("coordinator"), count, index)
    return rest


def main(argv: Optional[List[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(USAGE)
        return 0 if argv else 2
    command, overrides = argv[0], argv[1:]
    if command == "eval":
        from imap_jax.evaluate import main as evaluate_main

        return evaluate_main(overrides)
    if command == "labels":
        return labels(overrides)
    if command not in ("train", "sweep"):
        print(f"unknown command {command!r}; {USAGE}", file=sys.stderr)
        return 2
    try:
        resume_dir, overrides = split_resume(overrides)
        overrides = join_processes(overrides, command)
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


def labels(overrides: List[str]) -> int:
    """`labels RUN=<run dir>`: print `host.label_totals` of the run's metrics.jsonl (labelled pairs
    per seed, the first labelled iteration, the reward model's fit and, with JUDGE=llm, the judge's
    sums: pairs labelled by the model, fallbacks, "similar" answers, errors, retries, latency).
    Works on a finished, running or killed run. Exit code 2 without a metrics.jsonl."""
    from imap_jax import host

    own, rest = split_keys(overrides, ("run",))
    path = Path(own.get("run") or "") / host.METRICS_FILE
    if rest or not own.get("run") or not path.is_file():
        print(f"labels needs RUN=<run dir> holding {host.METRICS_FILE}"
              + (f" (not found: {path})" if own.get("run") else "") + f"; {USAGE}", file=sys.stderr)
        return 2
    totals = host.label_totals(host._read_rows(path, upto=sys.maxsize))
    print(json.dumps(totals, indent=2))
    return 0
