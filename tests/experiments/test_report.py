"""experiments.report: the paper-format table, rliable IQM, and the figures."""
import json

import numpy as np
import pytest

from experiments import report


def _runs():
    runs = []
    for algo, base in (("imap", 100.0), ("sparse_mappo", 10.0)):
        for seed in range(5):
            curve = [base * f for f in (0.0, 0.5, 1.0)]
            runs.append({"env": "halfcheetah_2x3", "algo": algo, "seed": seed,
                         "final": base + seed, "steps": [0, 10, 20], "curve": curve})
    return runs


def test_iqm_matches_hand_computation():
    # IQM of 8 scores: mean of the middle 4 (rliable trims 25% on each side).
    scores = np.array([100.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, -50.0])
    point, lo, hi = report.iqm_with_ci(scores, reps=200)
    assert point == pytest.approx(np.mean([2.0, 3.0, 4.0, 5.0]))
    assert lo <= point <= hi


def test_markdown_table_has_mean_std_and_iqm():
    text = report.markdown_table(_runs(), reps=200)
    # imap finals 100..104: mean 102, std sqrt(2)
    assert "102.0 ± 1.4" in text
    assert "12.0 ± 1.4" in text
    assert "| halfcheetah_2x3 |" in text
    assert "IQM" in text or "Interquartile" in text


def test_write_report_makes_table_and_figures(tmp_path):
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"experiment": "demo", "machine": "test", "runs": _runs()}))
    out = report.write_report(path, reps=100)
    assert out["table"].read_text().startswith("# demo")
    for key in ("curves", "boxes"):
        data = out[key].read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_every_algorithm_keeps_its_colour_in_every_panel_and_the_legend_names_all():
    import matplotlib.pyplot as plt

    # a second task that lacks imap: sparse_mappo must keep its colour there
    runs = _runs() + [dict(r, env="hopper_3x1", algo=a) for r in _runs() if r["algo"] == "sparse_mappo"
                      for a in ("sparse_mappo", "sl_mappo")]
    colors = report.algo_colors(runs)
    assert len(set(colors.values())) == 3
    fig = report.curves_figure(runs)
    try:
        by_panel = [{line.get_label(): line.get_color() for line in ax.lines} for ax in fig.axes]
        assert by_panel[0] == {"imap": colors["imap"], "sparse_mappo": colors["sparse_mappo"]}
        assert by_panel[1] == {"sparse_mappo": colors["sparse_mappo"], "sl_mappo": colors["sl_mappo"]}
        legend = [t.get_text() for t in fig.legends[0].get_texts()]
        assert legend == ["imap", "sparse_mappo", "sl_mappo"]
    finally:
        plt.close(fig)


def test_load_rejects_incomplete_runs(tmp_path):
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"runs": [{"env": "x", "algo": "y"}]}))
    with pytest.raises(ValueError, match="lacks"):
        report.load(path)


def _check_marl_eval_layout(data):
    """What marl-eval's data_process_pipeline / create_matrices_for_rliable read: every run
    holds the same step_<k> keys in order with an int step_count and lists of numbers, and
    ends with absolute_metrics (no step_count)."""
    for env, tasks in data.items():
        step_keys = None
        for task, algos in tasks.items():
            for algo, runs in algos.items():
                assert env == env.lower() and task == task.lower() and algo == algo.lower()
                for run_name, steps in runs.items():
                    keys = list(steps)
                    assert keys[-1] == report.ABSOLUTE and "step_count" not in steps[report.ABSOLUTE]
                    assert keys[:-1] == [f"step_{k}" for k in range(len(keys) - 1)]
                    step_keys = step_keys or keys
                    assert keys == step_keys                       # same logging steps everywhere
                    counts = [steps[k]["step_count"] for k in keys[:-1]]
                    assert all(isinstance(c, int) for c in counts) and counts == sorted(counts)
                    for metrics in steps.values():
                        for name, values in metrics.items():
                            if name != "step_count":
                                assert isinstance(values, list) and all(isinstance(v, float) for v in values)


def test_marl_eval_layout_with_per_episode_scores_and_from_older_results(tmp_path):
    runs = [{"env": "halfcheetah_2x3", "algo": "imap", "seed": s, "final": 2.0, "steps": [64, 128],
             "curve": [1.0, 2.0], "eval_returns": [[0.0, 2.0], [1.0, 3.0]], "absolute_returns": [2.5] * 20}
            for s in (1, 0)]
    runs += [{"env": "protoss_5_vs_5", "algo": "IMAP", "seed": 0, "final": 50.0, "steps": [64, 128],
              "curve": [25.0, 50.0], "eval_returns": [[1.0, 2.0], [3.0, 4.0]],
              "eval_won": [[0.0, 1.0], [1.0, 1.0]], "absolute_returns": [4.0] * 20,
              "absolute_won": [1.0] * 15 + [0.0] * 5}]
    runs += [{"env": "swimmer_2x1", "algo": "imap", "seed": s, "final": 7.0, "steps": [64, 128],
              "curve": [6.0, 7.0]} for s in (0, 1)]       # an older results file: no per-episode scores
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"experiment": "demo", "runs": runs}))
    data = json.loads(report.write_report(path, reps=50)["marl_eval"].read_text())
    _check_marl_eval_layout(data)
    assert set(data) == {"mamujoco", "combat_grid"}
    cheetah = data["mamujoco"]["halfcheetah_2x3"]["imap"]
    assert list(cheetah) == ["seed_0", "seed_1"]
    assert cheetah["seed_0"]["step_1"] == {"step_count": 128, "episode_return": [1.0, 3.0]}
    assert len(cheetah["seed_0"]["absolute_metrics"]["episode_return"]) == 20
    combat = data["combat_grid"]["protoss_5_vs_5"]["imap"]["seed_0"]
    # win rates in marl-eval's [0, 1] (results.json, table.md and the plots keep %)
    assert combat["step_0"] == {"step_count": 64, "episode_return": [1.0, 2.0], "win_rate": [0.5]}
    assert combat["absolute_metrics"]["win_rate"] == [0.75]
    assert data["mamujoco"]["swimmer_2x1"]["imap"]["seed_0"]["absolute_metrics"] == {"episode_return": [7.0]}


def test_panels_name_the_score_a_win_rate_where_wins_were_recorded():
    combat = {"env": "protoss_5_vs_5", "algo": "imap", "eval_won": [[1.0, 0.0]]}
    mujoco = {"env": "hopper_3x1", "algo": "imap"}
    runs = [combat, mujoco]
    assert report._axis_label(runs, "protoss_5_vs_5", "episode return") == "win rate (%)"
    assert report._axis_label(runs, "hopper_3x1", "episode return") == "episode return"


def test_a_win_rate_band_stays_inside_0_100_and_a_return_band_is_left_alone():
    mean, std = np.array([5.0, 50.0, 95.0]), np.array([10.0, 10.0, 10.0])
    low, high = report._band(mean, std, rate=True)
    np.testing.assert_array_equal(low, [0.0, 40.0, 85.0])
    np.testing.assert_array_equal(high, [15.0, 60.0, 100.0])
    low, high = report._band(mean, std, rate=False)
    np.testing.assert_array_equal(low, [-5.0, 40.0, 85.0])
