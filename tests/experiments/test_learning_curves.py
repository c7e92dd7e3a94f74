"""experiments/learning_curves.py: the smoothing and a figure from run folders."""
import json

import numpy as np

from experiments import learning_curves


def test_smoothed_is_a_trailing_mean_that_skips_missing_returns():
    values = np.array([1.0, np.nan, 3.0, 5.0])
    np.testing.assert_allclose(learning_curves.smoothed(values, 2), [1.0, 1.0, 3.0, 4.0])
    assert np.isnan(learning_curves.smoothed(np.array([np.nan, 2.0]), 1)[0])


def test_main_plots_runs_and_names_their_win_rate(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    rows = [{"env_steps": 1024 * (i + 1), "train/episode_return": None if i == 0 else float(i)} for i in range(5)]
    (run / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    (run / "config.json").write_text(json.dumps({"env": "protoss_5_vs_5", "algo": "dense_mappo"}))
    (run / "eval.json").write_text(json.dumps({"win_rate": 61.25, "episodes_per_seed": 256}))
    steps, ret = learning_curves.curve(run)
    assert steps.tolist() == [1024.0 * (i + 1) for i in range(5)] and np.isnan(ret[0]) and ret[4] == 4.0
    assert learning_curves.label(run) == "protoss_5_vs_5 dense_mappo (won 61.2% of 256)"
    out = tmp_path / "curves.png"
    assert learning_curves.main([f"OUT={out}", "WINDOW=2", str(run)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert learning_curves.main([f"OUT={out}", str(tmp_path / "missing")]) == 2
