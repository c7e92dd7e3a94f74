"""Issue 29, item 6: the core install trains, and bad inputs fail early.

Every bad command line of `python -m imap_jax train` exits 2 with one line on stderr, before a
run folder exists or anything compiles (the `ENV_*` options are checked against the env family
in `Config`); the host loop runs without tensorboardX (TensorBoard, in the experiments extra,
is skipped with one note; metrics.jsonl is still written)."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from imap_jax import cli, host
from imap_jax.config import parse_overrides

ROOT = Path(__file__).resolve().parents[2]

# (arguments, a phrase of the one-line error)
BAD_INPUTS = [
    ("ENV=hopper ENV_EPISODE_LENGTH=abc", "ENV_EPISODE_LENGTH=abc must be a whole number >= 1"),
    ("ENV=protoss_5_vs_5 ENV_PHYSICS=native", "ENV_PHYSICS is not one of its options"),
    ("ENV=hopper ENV_EPISODE_LENGTH=0", "ENV_EPISODE_LENGTH=0 must be a whole number >= 1"),
    ("ENV=hopper ENV_EPISODE_LENGTH=2.5", "ENV_EPISODE_LENGTH=2.5 must be a whole number"),
    ("ENV=hopper ENV_AGENT_OBSK=-1", "ENV_AGENT_OBSK=-1 must be a whole number >= 0"),
    ("ENV=hopper ENV_PHYSICS=warp", "ENV_PHYSICS=warp is unknown; choose one of auto, native"),
    ("ENV=hopper ENV_FRAME_SKIP=2", "ENV_FRAME_SKIP is not one of its options"),
    ("ENV=hopper ENV_REWARD=dense", "ENV_REWARD=dense cannot be set: ALGO=imap"),
    ("ENV=protoss_5_vs_5 ENV_P_REFLECT=2", "ENV_P_REFLECT=2 must be a number in [0, 1]"),
    ("ENV=protoss_5_vs_5 ENV_TIMEOUT_REWARD=1", "ENV_TIMEOUT_REWARD=1 must be a number in [-1, 0]"),
    ("ENV=protoss_5_vs_5 ENV_SEQUENTIAL_SHOTS=maybe", "ENV_SEQUENTIAL_SHOTS=maybe must be true or false"),
    ("ENV=protoss_5_vs_5 ENV_EPISODE_LENGTH=abc", "ENV_EPISODE_LENGTH=abc must be a whole number"),
    ("ENV=toy_continuous ENV_NUM_AGENTS=0", "ENV_NUM_AGENTS=0 must be a whole number >= 1"),
    ("ENV=toy_discrete ENV_PHYSICS=native", "ENV_PHYSICS is not one of its options"),
    ("ENV=nope", "ENV=nope is unknown"),
    ("ALGO=qmix", "ALGO=qmix is unknown"),
    ("LR=abc", "LR=abc is not a number"),
    ("FOO=1", "FOO is not a config key"),
    ("ENV", "is not KEY=value"),
    ("TOTAL_STEPS=10", "TOTAL_STEPS=10 is below one iteration"),
    ("ENV=hopper RESUME=runs/x", "RESUME continues a run with its saved config"),
]


def _check_one_line(rc, out, err, phrase, out_dir):
    lines = err.strip().splitlines()
    assert rc == 2, (rc, err)
    assert len(lines) == 1 and out.strip() == "", (out, err)
    assert phrase in lines[0], lines[0]
    assert not out_dir.exists(), f"a run folder was left behind: {sorted(out_dir.rglob('*'))}"


@pytest.mark.parametrize("args, phrase", BAD_INPUTS, ids=[a for a, _ in BAD_INPUTS])
def test_a_bad_input_exits_2_with_one_line_and_no_run_folder(args, phrase, tmp_path, capfd):
    out_dir = tmp_path / "runs"
    rc = cli.main(["train", *args.split(), f"OUT_DIR={out_dir}"])
    out, err = capfd.readouterr()
    _check_one_line(rc, out, err, phrase, out_dir)


@pytest.mark.parametrize("args, phrase", BAD_INPUTS[:2], ids=[a for a, _ in BAD_INPUTS[:2]])
def test_the_issues_bad_inputs_through_python_dash_m(args, phrase, tmp_path):
    out_dir = tmp_path / "runs"
    result = subprocess.run([sys.executable, "-m", "imap_jax", "train", *args.split(), "TOTAL_STEPS=8192",
                             f"OUT_DIR={out_dir}"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    _check_one_line(result.returncode, result.stdout, result.stderr, phrase, out_dir)


def test_the_host_loop_runs_without_tensorboardx(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "tensorboardX", None)   # `import tensorboardX` raises ImportError
    cfg = parse_overrides(["ENV=toy_discrete", "ALGO=sparse_mappo", "SEEDS=1", "TOTAL_STEPS=64", "NUM_ENVS=4",
                           "ROLLOUT_LEN=16", "MINIBATCH_SIZE=32", "EPOCHS=1", "HIDDEN=16", "ENV_EPISODE_LENGTH=8"])
    summary = host.run(cfg, tmp_path / "run", progress=False)
    assert summary["iterations"] == 1
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1]
    assert not (tmp_path / "run" / "tb").exists()
    notes = [line for line in capsys.readouterr().err.splitlines() if "tensorboardX" in line]
    assert len(notes) == 1 and "pip install -e '.[experiments]'" in notes[0], notes


def test_drawing_without_matplotlib_says_which_extra(tmp_path, monkeypatch, capsys):
    from types import SimpleNamespace

    from imap_jax import evaluate, sweep

    monkeypatch.setitem(sys.modules, "matplotlib", None)
    combat = SimpleNamespace(config=SimpleNamespace(family="combat"))
    message = evaluate.render_episode(combat, None, tmp_path / "episode.gif")
    assert message == ("no rendering: drawing a combat episode needs matplotlib, which the core install "
                       "leaves out: pip install -e '.[experiments]'.")
    assert sweep.plot([], tmp_path / "final_return.png") is None
    note, = capsys.readouterr().err.splitlines()
    assert "final_return.png needs matplotlib" in note and "[experiments]" in note
    assert not (tmp_path / "final_return.png").exists()
