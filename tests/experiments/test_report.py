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


def test_load_rejects_incomplete_runs(tmp_path):
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"runs": [{"env": "x", "algo": "y"}]}))
    with pytest.raises(ValueError, match="lacks"):
        report.load(path)
