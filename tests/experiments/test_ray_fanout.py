"""experiments.run on a real local Ray cluster (issue 28, part 1): the toy experiment's 4 cells
sent as Ray tasks, the driver killed after a cell finished and run again, against the same
cells trained one after another in this process; and LIST=true / CELL=."""
import fcntl
import json
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from experiments import run

ROOT = Path(run.__file__).resolve().parent.parent
ARGS = ["toy", "ALGOS=sparse_mappo,sl_mappo", "EVAL_EPISODES=2"]   # 2 tasks x 2 entries, 2 seeds
CELLS = {(t, a) for t in run.TOY_TASKS for a in ("sparse_mappo", "sl_mappo")}
METRICS = ("seed", "final", "steps", "curve", "train_steps", "train_return", "absolute_step",
           "eval_returns", "absolute_returns")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


START_TRIES = 2   # the raylet gives its dashboard agent 15 s (fixed in Ray) to start: a loaded machine can miss it
AGENT_TIMEOUT = "Timed out waiting for file"   # the raylet's fatal line when it does


def _start_head(temp: Path, env):
    """`ray start --head --block` in its own process group; `-> (process, address)` once it says
    it started, or `(None, log)` when it exited first."""
    ports = [_free_port() for _ in range(6)]
    log = temp / "head.log"
    with open(log, "w") as f:
        head = subprocess.Popen(
            [str(Path(sys.executable).with_name("ray")), "start", "--head", "--block", "--num-cpus=2",
             "--num-gpus=0", "--include-dashboard=false", "--node-ip-address=127.0.0.1", f"--port={ports[0]}",
             f"--dashboard-agent-grpc-port={ports[1]}", f"--dashboard-agent-listen-port={ports[2]}",
             f"--runtime-env-agent-port={ports[3]}", f"--ray-client-server-port={ports[4]}",
             f"--metrics-export-port={ports[5]}", f"--temp-dir={temp}", "--disable-usage-stats"],
            env=env, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
    while head.poll() is None and "Ray runtime started" not in log.read_text():
        time.sleep(1)
    if head.poll() is not None:
        _stop(head)
        raylet = [line for path in temp.glob("session_*/logs/raylet.out") for line in path.read_text().splitlines()
                  if " C " in line]   # Ray's fatal lines
        return None, "\n".join(raylet) or log.read_text()[-2000:]
    return head, f"127.0.0.1:{ports[0]}"


def _stop(head: subprocess.Popen) -> None:
    """End the head's process group: SIGTERM, then SIGKILL until no process of it is left."""
    try:
        os.killpg(head.pid, signal.SIGTERM)
        head.wait(timeout=60)
    except (ProcessLookupError, subprocess.TimeoutExpired):
        pass
    for _ in range(120):
        try:
            os.killpg(head.pid, signal.SIGKILL)
        except ProcessLookupError:
            break
        time.sleep(0.5)
    head.wait()


@pytest.fixture(scope="module")
def ray_head():
    """A Ray head on 127.0.0.1 with 2 CPUs, its own ports, temp dir and process group; stopped at
    the end (on failure too) by signalling that group, which holds every process it started.
    Ray's adjustable start-up timeouts are raised for a loaded machine."""
    pytest.importorskip("ray")
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0", RAY_agent_register_timeout_ms="600000",
               RAY_worker_register_timeout_seconds="600", RAY_worker_niceness="0")
    env.pop("RAY_ADDRESS", None)
    head, logs, temps = None, [], []
    try:
        for _ in range(START_TRIES):
            temp = Path(tempfile.mkdtemp(prefix="ray"))   # short: Ray's socket paths stay under 108 chars
            temps.append(temp)
            head, address = _start_head(temp, env)
            if head is not None:
                break
            logs.append(address)
        if head is None and all(AGENT_TIMEOUT in log for log in logs):
            pytest.skip(f"no Ray head could start here in {START_TRIES} tries: each time its raylet gave up "
                        "on its dashboard agent after Ray's fixed 15 s (a machine too loaded to start Ray)")
        assert head is not None, f"no Ray head started in {START_TRIES} tries:\n" + "\n".join(logs)
        probe = subprocess.run([sys.executable, "-c", f"import ray; ray.init(address={address!r}); "
                                "print(ray.cluster_resources()['CPU'])"],
                               env=env, capture_output=True, text=True, timeout=600)
        assert probe.returncode == 0 and float(probe.stdout.split()[-1]) == 2.0, probe.stderr[-2000:]
        yield address, env
    finally:
        if head is not None:
            _stop(head)
        for temp in temps:
            shutil.rmtree(temp, ignore_errors=True)


def _driver(out: Path, head, *extra: str) -> subprocess.Popen:
    address, env = head
    env = dict(env, RAY_ADDRESS=address, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-m", "experiments.run", *ARGS, f"OUT={out}", "CLUSTER=ray", *extra],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)


def _recorded(results: Path):
    try:
        return {(r["env"], r["algo"]) for r in json.loads(results.read_text())["runs"]}
    except (OSError, ValueError):
        return set()


def _by_seed(results: Path):
    return {(r["env"], r["algo"], r["seed"]): {k: r[k] for k in METRICS}
            for r in json.loads(results.read_text())["runs"]}


def _wait_for_lock(path: Path, timeout: float = 300) -> None:
    """Until no process holds the cell lock `path` (released when its holder dies)."""
    if not path.exists():
        return
    deadline = time.time() + timeout
    with open(path) as f:
        while True:
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)
                return
            except BlockingIOError:
                assert time.time() < deadline, f"{path} still held {timeout} s after the driver was killed"
                time.sleep(0.5)


def _files(out: Path, cells):
    """mtime and size of every file of the finished cells' run directories."""
    files = {}
    for task, label in cells:
        for path in (out / "toy_reduced" / "runs" / f"{task}_{label}").rglob("*"):
            if path.is_file() and path.name != run.CELL_LOCK:
                files[str(path)] = (path.stat().st_mtime_ns, path.stat().st_size)
    return files


def test_list_prints_every_cell_with_the_command_that_runs_it_alone(tmp_path, capsys):
    assert run.main([*ARGS, f"OUT={tmp_path}", "LIST=true", "SEEDS=3"]) == 0
    lines = [line.split("\t") for line in capsys.readouterr().out.splitlines()]
    assert [line[0] for line in lines] == ["0", "1", "2", "3"]
    assert {(t, a) for _, t, a, _, _ in lines} == CELLS and {line[3] for line in lines} == {"new"}
    assert not (tmp_path / "toy_reduced").exists()                     # listing writes nothing
    for index, task, label, _, command in lines:
        words = shlex.split(command)
        assert words[:4] == ["python", "-m", "experiments.run", "toy"]
        assert {f"ENVS={task}", f"ALGOS={label}", "SEEDS=3", "EVAL_EPISODES=2", f"OUT={tmp_path}"} <= set(words)
        assert not any(w.startswith(("LIST=", "CLUSTER=")) for w in words)
        # the command, listed, is that one cell (same options, so same Config)
        assert run.main([*words[3:], "LIST=true"]) == 0
        assert capsys.readouterr().out.split("\t")[1:3] == [task, label]
    assert run.main([*ARGS, f"OUT={tmp_path}", "LIST=true", "CELL=2"]) == 0
    assert capsys.readouterr().out.split("\t")[:3] == lines[2][:3]
    assert run.main([*ARGS, f"OUT={tmp_path}", "LIST=true", "CELL=4"]) == 2
    assert run.main([*ARGS, f"OUT={tmp_path}", "CLUSTER=slurm"]) == 2


@pytest.mark.ray_cluster   # not in make test until it has passed once: make test-ray
def test_ray_cells_equal_the_sequential_run_and_a_killed_driver_redoes_no_finished_cell(tmp_path, ray_head):
    # the Ray run: the driver is killed once a cell is in results.json, then run again
    ray_out = tmp_path / "ray"
    results = ray_out / "toy_reduced" / "results.json"
    driver = _driver(ray_out, ray_head)
    try:
        deadline = time.time() + 480
        while not _recorded(results):
            assert driver.poll() is None, driver.stdout.read()[-3000:]
            assert time.time() < deadline, "no cell finished on the Ray cluster"
            time.sleep(0.2)
        os.killpg(driver.pid, signal.SIGKILL)
    finally:
        if driver.poll() is None:
            os.killpg(driver.pid, signal.SIGKILL)
        driver.wait()
    done = _recorded(results)
    assert done < CELLS, "every cell had finished before the kill: nothing left to resume"
    runs = ray_out / "toy_reduced" / "runs"
    for task, label in CELLS - done:   # until the killed driver's tasks are gone (they hold the cell locks)
        _wait_for_lock(runs / f"{task}_{label}" / run.CELL_LOCK)
    earlier = {c for c in CELLS - done if (runs / f"{c[0]}_{c[1]}" / run.CELL_FILE).exists()}
    before = _files(ray_out, done | earlier)
    assert sum(Path(p).name == run.CELL_FILE for p in before) == len(done | earlier)

    again = _driver(ray_out, ray_head)
    output, _ = again.communicate(timeout=600)
    assert again.returncode == 0, output[-3000:]
    for task, label in done:
        assert f"{task} {label}: already in" in output
    for task, label in earlier:   # finished on a worker, not yet recorded when the driver died
        assert f"{task} {label}: finished earlier" in output
    assert output.count("submitted to Ray") == len(CELLS - done - earlier)
    assert _files(ray_out, done | earlier) == before       # no file of a finished cell rewritten
    assert _recorded(results) == CELLS
    for task, label in CELLS:   # every cell's rows also left beside its run by the worker
        assert (ray_out / "toy_reduced" / "runs" / f"{task}_{label}" / run.CELL_FILE).exists()

    # the same 4 cells, one after another in this process
    seq_out = tmp_path / "seq"
    assert run.main([*ARGS, f"OUT={seq_out}"]) == 0
    sequential = _by_seed(seq_out / "toy_reduced" / "results.json")
    assert len(sequential) == 2 * len(CELLS)
    assert _by_seed(results) == sequential
