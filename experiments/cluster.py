"""`experiments.run ... CLUSTER=ray`: every cell of an experiment as one task on a Ray cluster.

    pip install -e '.[cluster]'                  # ray, on the driver and on every node
    RAY_ADDRESS=<head>:6379 python -m experiments.run mamujoco BUDGET=full CLUSTER=ray OUT=<shared dir>

The driver (this process) connects to the cluster named by `RAY_ADDRESS` (unset: Ray's own
default, a running local cluster or a new one on this machine) and submits each cell that is
not finished yet (a (task, entry) of `experiments.run`) as one Ray task asking for
`CELL_CPUS` CPUs (default 1) and `CELL_GPUS` GPUs (default 0; a fraction shares a GPU).
The task runs `experiments.run.run_cell` on whichever node Ray picks: it trains the cell into
its run directory under `OUT`, which must be a filesystem every node sees at the same path, and
leaves its rows in `cell.json` there. As each task returns, the driver adds its rows to
`results.json` and rewrites the report (`experiments.run.Results`, the update
`experiments.merge` also uses).

A task that fails (an exception, its worker or node gone) is submitted again, at most `RETRIES`
more times (default 2); it resumes from the cell's checkpoints. A cell that still fails is
reported at the end and the command exits 1; the others are recorded. A driver that is killed
takes its running tasks with it (Ray ends a dead driver's tasks); the same command again skips
the cells in results.json, records the ones whose task finished after all (their `cell.json`),
and resubmits the others, which resume from their checkpoints. A cell's lock (`cell.lock`)
makes a new task wait until a task of the killed driver has really stopped.

Workers import this repository's `experiments` package from the driver's checkout path (set as
PYTHONPATH in the job's runtime environment), so the checkout, like OUT, must be on the shared
filesystem, or installed at the same path on every node.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Callable, Dict, List, Sequence, Tuple

RETRIES = 2   # more tries of a failed cell before it is reported
ROOT = Path(__file__).resolve().parent.parent


class ClusterError(RuntimeError):
    """Ray is missing or the cluster cannot be reached."""


def _train(cell, eval_episodes: int, code: str, budget: Dict[str, object], reuse: bool):
    """The body of one Ray task: train one cell (on a worker)."""
    from experiments import run

    return run.run_cell(cell, eval_episodes, code, budget, reuse=reuse)


def _runtime_env() -> Dict[str, object]:
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    env = {"PYTHONPATH": path,
           "XLA_PYTHON_CLIENT_PREALLOCATE": os.environ.get("XLA_PYTHON_CLIENT_PREALLOCATE", "false")}
    return {"env_vars": env}


def connect():
    """`import ray` and join the cluster (`RAY_ADDRESS`); `-> the ray module`."""
    try:
        import ray
    except ImportError:
        from imap_jax import missing_extra

        raise ClusterError(missing_extra("CLUSTER=ray", "ray", "cluster")) from None
    if not ray.is_initialized():
        try:
            ray.init(address=os.environ.get("RAY_ADDRESS") or None, runtime_env=_runtime_env(),
                     log_to_driver=True)
        except (ConnectionError, RuntimeError, ValueError) as err:
            raise ClusterError(f"CLUSTER=ray: cannot join the Ray cluster at "
                               f"{os.environ.get('RAY_ADDRESS') or 'the default address'} ({err})") from err
    return ray


def run_cells(cells: Sequence, finished: Callable[[object, List[Dict[str, object]]], None], *,
              eval_episodes: int, code: str, budget: Dict[str, object], reuse: bool = True,
              cpus: float = 1.0, gpus: float = 0.0, retries: int = RETRIES,
              name: str = "") -> List[Tuple[object, str]]:
    """Run every cell as a Ray task; `finished(cell, rows)` as each one returns (in the order they
    finish). `-> [(cell, why)]` of the cells that failed `1 + retries` times."""
    if retries < 0 or cpus < 0 or gpus < 0:
        raise ClusterError("RETRIES, CELL_CPUS and CELL_GPUS cannot be negative")
    ray = connect()
    available = ray.cluster_resources()
    if cpus > available.get("CPU", 0) or gpus > available.get("GPU", 0):
        raise ClusterError(f"a cell asks for CELL_CPUS={cpus:g} CELL_GPUS={gpus:g}, more than the "
                           f"cluster has in all (it has {available.get('CPU', 0):g} CPUs, "
                           f"{available.get('GPU', 0):g} GPUs)")
    # max_retries=0: the retries are counted here, so that each is reported
    task = ray.remote(num_cpus=cpus, num_gpus=gpus, max_retries=0)(_train)
    prefix = f"[{name}] " if name else ""

    def submit(cell):
        return task.remote(cell, eval_episodes, code, budget, reuse)

    pending = {}
    for cell in cells:
        print(f"{prefix}{cell.task} {cell.label}: submitted to Ray (CPU {cpus:g}, GPU {gpus:g})", flush=True)
        pending[submit(cell)] = (cell, 1)
    failed: List[Tuple[object, str]] = []
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        cell, attempt = pending.pop(ready[0])
        try:
            rows = ray.get(ready[0])
        except ray.exceptions.RayError as err:
            why = str(err).strip().splitlines()[-1] if str(err).strip() else type(err).__name__
            if attempt <= retries:
                print(f"{prefix}{cell.task} {cell.label}: try {attempt} failed ({why}); "
                      f"retrying ({attempt} of {retries} retries)", flush=True)
                pending[submit(cell)] = (cell, attempt + 1)
            else:
                print(f"{prefix}{cell.task} {cell.label}: failed {attempt} times, last: {why}", flush=True)
                failed.append((cell, f"failed {attempt} times, last: {why}"))
            continue
        finished(cell, rows)
    return failed
