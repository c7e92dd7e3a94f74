"""experiments.merge: one table from results files written by separate `experiments.run` processes."""
import json
import pathlib
import shutil
import subprocess

import pytest

from experiments import merge, run

OPTS = {"budget": "cpu", "seeds": 2, "eval_episodes": 2, "overrides": ["ACTOR=mlp"]}


def _write(out, env, algos, finals, date, seeds=2, overrides=("ACTOR=mlp",)):
    """A results.json as `experiments.run ... OUT=out` leaves it (absolute run dirs, OUT in the command)."""
    folder = out / "combat_cpu"
    folder.mkdir(parents=True)
    runs = [{"env": env, "algo": algo, "seed": s, "final": finals[algo] + s, "steps": [1, 2],
             "curve": [0.0, finals[algo] + s], "run_dir": str(folder / "runs" / f"{env}_{algo}"),
             "code": "abc1234"}
            for algo in algos for s in range(seeds)]
    results = {"experiment": "combat (x)", "budget": dict(OPTS, seeds=seeds, overrides=list(overrides)),
               "machine": "CPU x1", "command": f"python -m experiments.run combat ENVS={env} OUT={out}",
               "date": date, "runs": runs}
    path = folder / "results.json"
    path.write_text(json.dumps(results))
    return path


def test_merge_adds_replaces_and_keeps_provenance_without_paths(tmp_path, capsys):
    first = _write(tmp_path / "a", "protoss_5_vs_5", ("imap", "sparse_mappo"), {"imap": 10.0, "sparse_mappo": 0.0}, "day 1")
    again = _write(tmp_path / "b", "protoss_5_vs_5", ("imap",), {"imap": 40.0}, "day 3")
    other = _write(tmp_path / "c", "zerg_5_vs_5", ("imap",), {"imap": 20.0}, "day 2")
    dest = tmp_path / "table" / "results.json"
    assert merge.main([str(dest), str(first)]) == 0
    assert merge.main([str(dest), str(again), str(other)]) == 0     # extends the existing DEST
    merged = json.loads(dest.read_text())
    pairs = {(r["env"], r["algo"]): [] for r in merged["runs"]}
    for r in merged["runs"]:
        pairs[(r["env"], r["algo"])].append(r["final"])
    # protoss imap replaced by the later file (both seeds), sparse_mappo kept, zerg added
    assert pairs == {("protoss_5_vs_5", "sparse_mappo"): [0.0, 1.0], ("protoss_5_vs_5", "imap"): [40.0, 41.0],
                     ("zerg_5_vs_5", "imap"): [20.0, 21.0]}
    by = {(r["env"], r["algo"]): r for r in merged["runs"]}
    assert by[("protoss_5_vs_5", "sparse_mappo")]["date"] == "day 1"
    assert by[("zerg_5_vs_5", "imap")]["date"] == "day 2" and merged["date"] == "day 1; day 2; day 3"
    assert by[("zerg_5_vs_5", "imap")]["code"] == "abc1234"
    text = dest.read_text()
    assert str(tmp_path) not in text                              # no machine path survives
    assert by[("zerg_5_vs_5", "imap")]["run_dir"] == "<OUT>/combat_cpu/runs/zerg_5_vs_5_imap"
    assert by[("zerg_5_vs_5", "imap")]["command"].endswith("OUT=<out>")
    table = (dest.parent / "table.md").read_text()
    assert "40.5 ± 0.5" in table and "20.5 ± 0.5" in table        # the report is rewritten
    assert "44.0 ± " in table                                     # the paper's protoss IMAP beside it
    assert (dest.parent / "curves.png").exists() and (dest.parent / "marl_eval.json").exists()


def test_merge_takes_folders_for_their_results_json(tmp_path, capsys):
    first = _write(tmp_path / "a", "protoss_5_vs_5", ("imap",), {"imap": 10.0}, "day 1")
    dest = tmp_path / "table"                        # not there yet: a folder to fill, not a file
    assert merge.main([str(dest), str(first.parent)]) == 0
    assert dest.is_dir() and (dest / "results.json").exists() and (dest / "table.md").exists()
    assert not (tmp_path / "table.md").exists()      # nothing written beside the folder


@pytest.mark.parametrize("change", [{"seeds": 3}, {"overrides": ("ACTOR=gru",)}])
def test_merge_refuses_another_budget_and_writes_nothing(tmp_path, capsys, change):
    first = _write(tmp_path / "a", "protoss_5_vs_5", ("imap",), {"imap": 1.0}, "d")
    odd = _write(tmp_path / "b", "zerg_5_vs_5", ("imap",), {"imap": 1.0}, "d", **change)
    dest = tmp_path / "table" / "results.json"
    assert merge.main([str(dest), str(first), str(odd)]) == 2
    assert "budget" in capsys.readouterr().err and not dest.exists()
    assert merge.main([str(dest), str(tmp_path / "missing.json")]) == 2
    assert "not a readable results.json" in capsys.readouterr().err


def test_scrub_command_replaces_paths_and_keeps_placeholders():
    assert merge.scrub_command("run combat OUT=/x/y SEEDS=3") == "run combat OUT=<out> SEEDS=3"
    kept = "run combat OUT=<a folder outside the repo>"
    assert merge.scrub_command(kept) == kept


def test_code_version_names_this_checkout():
    root = pathlib.Path(run.__file__).resolve().parent.parent
    if not (root / ".git").exists() or shutil.which("git") is None:
        assert run.code_version() == "unknown"
        return
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True,
                          text=True, check=True).stdout.strip()
    assert run.code_version() in (head, head + "+dirty")


def test_shared_entries_join_a_table_from_another_experiment(tmp_path, capsys):
    """--shared-entries: a question's file gives the table the entries both experiments define
    alike (pref_gamma's imap is mamujoco's imap); its own variants stay out; without the flag, or
    with nothing shared, nothing is written."""
    def results(out, experiment, algos, finals):
        folder = out / f"{experiment}_cpu"
        folder.mkdir(parents=True)
        runs = [{"env": env, "algo": algo, "seed": s, "final": finals[algo] + s, "steps": [1, 2],
                 "curve": [0.0, finals[algo] + s], "code": "abc1234"}
                for env in ("hopper_3x1", "walker2d_2x3") for algo in algos for s in range(2)]
        path = folder / "results.json"
        path.write_text(json.dumps({"experiment": f"{experiment} (x)", "budget": dict(OPTS, overrides=[]),
                                    "machine": "CPU x1", "date": "d", "runs": runs,
                                    "command": f"python -m experiments.run {experiment} OUT={out}"}))
        return path

    table = results(tmp_path / "a", "mamujoco", ("sl_mappo",), {"sl_mappo": 5.0})
    question = results(tmp_path / "b", "pref_gamma", ("imap", "imap_pref_gamma1"), {"imap": 1.0, "imap_pref_gamma1": 2.0})
    robots = results(tmp_path / "c", "robots", ("dense_mappo",), {"dense_mappo": 3.0})
    dest = tmp_path / "table" / "results.json"
    assert merge.main([str(dest), str(table)]) == 0
    assert merge.main([str(dest), str(question)]) == 2                          # another experiment
    assert "--shared-entries" in capsys.readouterr().err
    assert merge.main(["--shared-entries", str(dest), str(robots)]) == 2        # dense_mappo: not mamujoco's
    assert "no (task, entry)" in capsys.readouterr().err
    assert merge.main(["--shared-entries", str(dest), str(question)]) == 0
    out = capsys.readouterr().out
    assert "took hopper_3x1/imap; left" in out and "hopper_3x1/imap_pref_gamma1" in out
    merged = json.loads(dest.read_text())
    pairs = sorted({(r["env"], r["algo"]) for r in merged["runs"]})
    # walker2d is not a mamujoco task: only the table's own walker2d rows (from its own file) stay
    assert pairs == [("hopper_3x1", "imap"), ("hopper_3x1", "sl_mappo"), ("walker2d_2x3", "sl_mappo")]
    imap = [r for r in merged["runs"] if r["algo"] == "imap"]
    assert [r["final"] for r in imap] == [1.0, 2.0] and all("run pref_gamma" in r["command"] for r in imap)
    assert merged["experiment"] == "mamujoco (x)"


def test_results_label_names_its_experiment_back():
    """run writes `experiment.label` into results.json; merge reads the experiment back from it
    (every experiment, and a file from a name run does not define)."""
    for experiment in run.EXPERIMENTS.values():
        assert merge.experiment_of({"experiment": experiment.label}) is experiment
    assert merge.experiment_of({"experiment": "baselines_smoke"}) is None
    assert merge.experiment_of({}) is None
