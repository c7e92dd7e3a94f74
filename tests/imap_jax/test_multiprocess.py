"""Two processes joined by `jax.distributed.initialize` (CPU, gloo collectives, 127.0.0.1) train
the seed axis sharded over both (one seed each) and give the same run as one process training
both seeds: the metrics lines (per-seed returns included) and the actor of every seed are equal
bit for bit to one process with two CPU devices (the same one-seed program per device). Against
one process on one device (both seeds in one vmap) they agree to float rounding only;
tests/imap_jax/test_host_sharding.py covers that. Only process 0 writes the run directory. A
two-process run cut back to its first checkpoint (as if killed) and resumed by two processes
ends equal to the straight one."""
import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from imap_jax.checkpoint import load_actor

ARGS = ["ENV=toy_discrete", "ALGO=sparse_mappo", "SEEDS=2", "TOTAL_STEPS=128", "NUM_ENVS=4",
        "ROLLOUT_LEN=16", "MINIBATCH_SIZE=32", "EPOCHS=2", "HIDDEN=16", "ENV_EPISODE_LENGTH=8",
        "CHUNK_ITERS=1", "CKPT_EVERY=1"]
TIMEOUT_S = 1800   # compile time dominates; the machine's two cores may be shared


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _train(out_dir: Path, extra, env):
    return _imap_jax(["train", *ARGS, f"OUT_DIR={out_dir}", *extra], env)


def _imap_jax(args, env):
    cmd = [sys.executable, "-m", "imap_jax", *args]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _together(procs):
    """Every process's summary; a failed process leaves its partner waiting on the coordinator,
    so whatever is still running at the end is killed."""
    try:
        return [_finish(p) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()


def _joined(i: int, port: int):
    return [f"COORDINATOR=127.0.0.1:{port}", "NUM_PROCESSES=2", f"PROCESS_ID={i}"]


def _finish(proc):
    out, err = proc.communicate(timeout=TIMEOUT_S)
    assert proc.returncode == 0, err[-3000:]
    return json.loads(out[out.index("{"):])


def _run_dir(out_dir: Path) -> Path:
    (run_dir,) = [p for p in out_dir.iterdir() if p.is_dir()]
    return run_dir


def _rows(run_dir: Path):
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in row.items() if k != "time_s"} for row in rows]


@pytest.mark.long
def test_two_processes_equal_one_process_seed_by_seed(tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    port = _free_port()
    workers = [_train(tmp_path / "two", _joined(i, port), env) for i in range(2)]
    one = _train(tmp_path / "one", [], dict(env, XLA_FLAGS="--xla_force_host_platform_device_count=2"))
    *summaries, reference = _together(workers + [one])

    assert [(s["processes"], s["devices"]) for s in summaries] == [(2, 2), (2, 2)]
    assert (reference["processes"], reference["devices"]) == (1, 2)
    assert summaries[0]["run_dir"] == summaries[1]["run_dir"]   # one run folder, named by process 0
    two_dir, one_dir = _run_dir(tmp_path / "two"), _run_dir(tmp_path / "one")
    assert (two_dir / "checkpoints" / "1").is_dir() and (two_dir / "checkpoints" / "2").is_dir()

    two_rows, one_rows = _rows(two_dir), _rows(one_dir)
    assert len(two_rows) == 2   # written once (process 0), both seeds in every line
    assert all(len(r["train/episode_return_per_seed"]) == 2 for r in two_rows)
    assert two_rows == one_rows
    assert summaries[0]["final_return"] == reference["final_return"]

    two_actor, two_it = load_actor(two_dir)
    one_actor, one_it = load_actor(one_dir)
    assert two_it == one_it == 2
    for a, b in zip(jax.tree_util.tree_leaves(two_actor), jax.tree_util.tree_leaves(one_actor)):
        assert a.shape[0] == 2
        np.testing.assert_array_equal(a, b)

    # killed after iteration 1: the folder as a kill leaves it (checkpoint 1, no later one), resumed
    # by two processes; process 0 rewrites the metrics lines up to the checkpoint and appends
    cut = tmp_path / "cut"
    shutil.copytree(two_dir, cut)
    shutil.rmtree(cut / "checkpoints" / "2")
    (cut / "actor.msgpack").unlink()
    lines = (cut / "metrics.jsonl").read_text().splitlines(keepends=True)
    (cut / "metrics.jsonl").write_text("".join(lines[:1]))
    port = _free_port()
    resumed = _together([_imap_jax(["train", f"RESUME={cut}", *_joined(i, port)], env) for i in range(2)])
    assert [s["iterations"] for s in resumed] == [2, 2] and resumed[0]["run_dir"] == str(cut)
    assert _rows(cut) == two_rows
    cut_actor, cut_it = load_actor(cut)
    assert cut_it == 2
    for a, b in zip(jax.tree_util.tree_leaves(cut_actor), jax.tree_util.tree_leaves(two_actor)):
        np.testing.assert_array_equal(a, b)
