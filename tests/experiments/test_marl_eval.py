"""marl-eval's own pipeline (id-marl-eval 0.0.4, installed --no-deps: requirements/nodeps.txt),
unmodified, on what experiments.run writes and on every committed marl_eval*.json (issue 28):
its DiagnoseData, data_process_pipeline and create_matrices_for_rliable take each file as it is."""
import json
import zlib
from pathlib import Path

import numpy as np
import pytest

from experiments import marl_eval_check, report, run

RESULTS = Path(__file__).resolve().parents[2] / "experiments" / "results"
COMMITTED = sorted(RESULTS.glob("*/marl_eval*.json"))
OPTS = {"budget": "cpu", "seeds": 2, "eval_episodes": 3, "overrides": []}


def _row(env, algo, seed, steps=(100, 200, 300), combat=False):
    """A results row as experiments.run.train_entry writes it (per-episode scores, best policy)."""
    rng = np.random.default_rng(zlib.crc32(f"{env} {algo} {seed}".encode()))
    returns = rng.normal(size=(len(steps), 3)).round(3).tolist()
    won = (rng.random((len(steps), 3)) > 0.5).astype(float).tolist()
    row = {"env": env, "algo": algo, "seed": seed, "steps": list(steps),
           "eval_returns": returns, "absolute_returns": rng.normal(size=30).round(3).tolist()}
    if combat:
        row.update(eval_won=won, absolute_won=(rng.random(30) > 0.5).astype(float).tolist(),
                   curve=[100.0 * float(np.mean(w)) for w in won])
    else:
        row["curve"] = [float(np.mean(r)) for r in returns]
    row["final"] = row["curve"][-1]
    return row


def _files(folder):
    return {p.name: json.loads(p.read_text()) for p in sorted(folder.glob("marl_eval*.json"))}


def test_a_fresh_experiments_run_output_passes_marl_eval(tmp_path, monkeypatch):
    table = report.markdown_table
    monkeypatch.setattr(report, "markdown_table", lambda runs, reps=0, digits=1: table(runs, 20, digits))
    rows = [_row(t, a, s) for t in ("halfcheetah_2x3", "hopper_3x1") for a in ("imap", "sparse_mappo")
            for s in (0, 1)]
    rows += [_row(t, a, s, combat=True) for t in ("protoss_5_vs_5", "zerg_5_vs_5")
             for a in ("imap", "sparse_mappo") for s in (0, 1)]
    rows += [_row("zerg_5_vs_5", "imap_warmup", s, combat=True) for s in (0, 1)]   # on one map only
    run.write_results(tmp_path / "results.json", run.EXPERIMENTS["combat"], OPTS, "test", rows)
    files = _files(tmp_path)
    assert set(files) == {"marl_eval.json", "marl_eval.imap_warmup.json"}
    for name, raw in files.items():
        _, matrices = marl_eval_check.run_pipeline(raw)
        assert set(matrices) == set(raw), name
    main = files["marl_eval.json"]
    assert set(main) == {"mamujoco", "combat_grid"}
    assert set(main["combat_grid"]["zerg_5_vs_5"]) == {"imap", "sparse_mappo"}   # imap_warmup left out here
    assert set(files["marl_eval.imap_warmup.json"]["combat_grid"]) == {"zerg_5_vs_5"}
    env_matrix, curves = marl_eval_check.run_pipeline(main)[1]["combat_grid"]
    assert env_matrix["mean_win_rate"]["imap"].shape == (2, 2)            # runs x tasks
    assert curves["mean_norm_episode_return"]["imap"].shape == (2, 2, 3)  # runs x tasks x steps
    seed = main["combat_grid"]["protoss_5_vs_5"]["imap"]["seed_0"]
    rates = [seed[k]["win_rate"][0] for k in seed]
    assert all(0.0 <= r <= 1.0 for r in rates)                             # marl-eval's [0, 1]
    assert seed["absolute_metrics"]["episode_return"] == rows[
        next(i for i, r in enumerate(rows) if r["env"] == "protoss_5_vs_5" and r["algo"] == "imap")
    ]["absolute_returns"]                                                  # the best policy re-evaluated
    md = (tmp_path / report.MARL_EVAL_MD).read_text()
    assert "left out: imap_warmup (not on protoss_5_vs_5)" in md and "best policy re-evaluated" in md


def test_a_shorter_curve_restricts_the_steps_and_all_steps_keeps_the_full_curves(tmp_path):
    """Older results: per-seed means only, one cell resumed with its early points lost."""
    rows = [dict(_row(t, a, s, steps=(10, 20, 30, 40)), eval_returns=None) for t in ("hopper_3x1", "swimmer_2x1")
            for a in ("imap", "online_ipl") for s in (0, 1)]
    for r in rows:
        del r["eval_returns"], r["absolute_returns"]
        if (r["env"], r["algo"]) == ("hopper_3x1", "online_ipl"):
            r["steps"], r["curve"] = [30, 40], r["curve"][2:]
    old = [{"env": "terran_5_vs_5", "algo": "imap", "seed": s, "final": 25.0, "steps": [10, 20],
            "curve": [0.0, 25.0]} for s in (0, 1)]
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"experiment": "x", "runs": rows + old}))
    report.write_report(path, reps=20)
    files = _files(tmp_path)
    assert set(files) == {"marl_eval.json", "marl_eval.all_steps.json"}
    for raw in files.values():
        marl_eval_check.run_pipeline(raw)
    main, full = files["marl_eval.json"]["mamujoco"], files["marl_eval.all_steps.json"]["mamujoco"]
    assert [v["step_count"] for k, v in main["swimmer_2x1"]["imap"]["seed_0"].items() if k != "absolute_metrics"] == [30, 40]
    assert set(full["swimmer_2x1"]) == {"imap"} and len(full["swimmer_2x1"]["imap"]["seed_1"]) == 5
    combat = files["marl_eval.json"]["combat_grid"]["terran_5_vs_5"]["imap"]["seed_0"]
    assert combat["step_1"]["win_rate"] == [0.25] and combat["absolute_metrics"] == {"win_rate": [0.25]}
    md = (tmp_path / report.MARL_EVAL_MD).read_text()
    assert "hopper_3x1/online_ipl has 2" in md and "per-seed final score" in md
    report.write_marl_eval([r for r in rows if r["algo"] == "imap"], tmp_path)   # consistent now
    assert set(_files(tmp_path)) == {"marl_eval.json"}                            # the stale set is gone


def test_diagnosis_failures_are_reported():
    raw = {"mamujoco": {"a": {"x": {"seed_0": {"step_0": {"step_count": 1, "episode_return": [1.0]},
                                               "absolute_metrics": {"episode_return": [1.0]}}}},
                        "b": {"y": {"seed_0": {"step_0": {"step_count": 1, "episode_return": [1.0]},
                                               "absolute_metrics": {"episode_return": [1.0]}}}}}}
    with pytest.raises(marl_eval_check.MarlEvalError, match="valid_algorithms"):
        marl_eval_check.run_pipeline(raw)


def test_the_committed_results_have_their_marl_eval_files():
    assert COMMITTED, "no committed marl_eval*.json"
    for folder in {p.parent for p in COMMITTED}:
        runs = report.load(folder / "results.json")["runs"]
        assert set(report.marl_eval_files(runs)) == {p.name for p in folder.glob("marl_eval*.json")}, folder


@pytest.mark.parametrize("path", COMMITTED, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_every_committed_marl_eval_file_passes_marl_eval_and_is_up_to_date(path):
    raw = json.loads(path.read_text())
    _, matrices = marl_eval_check.run_pipeline(raw)
    assert set(matrices) == set(raw)
    regenerated = report.marl_eval_files(report.load(path.parent / "results.json")["runs"])[path.name][0]
    assert json.loads(json.dumps(regenerated)) == raw, f"{path} is stale: python -m experiments.report"


def test_only_the_seeds_every_cell_has_go_in(tmp_path):
    rows = [_row("hopper_3x1", a, s) for a in ("imap", "sl_mappo") for s in (0, 1, 2)]
    rows = [r for r in rows if (r["algo"], r["seed"]) != ("sl_mappo", 2)]
    files = report.marl_eval_files(rows)
    assert list(files["marl_eval.json"][0]["mamujoco"]["hopper_3x1"]["imap"]) == ["seed_0", "seed_1"]
    assert "hopper_3x1/imap has 3" in files["marl_eval.json"][1][0]
    marl_eval_check.run_pipeline(files["marl_eval.json"][0])
