"""experiments.compare: the bootstrap CI of a difference of means and the seeds it would need."""
import json
import math

import numpy as np
import pytest

from experiments import compare


def _row(env, algo, seed, final, absolute=None):
    row = {"env": env, "algo": algo, "seed": seed, "final": final}
    if absolute is not None:
        row["absolute_returns"] = absolute
    return row


def test_bootstrap_ci_separates_distinct_entries_and_not_overlapping_ones():
    a, b = np.array([10.0, 11.0, 12.0, 10.5, 11.5]), np.array([0.0, 1.0, 2.0, 0.5, 1.5])
    diff, lo, hi = compare.bootstrap_diff_ci(a, b)
    assert diff == pytest.approx(10.0) and 9.0 < lo < 10.0 < hi < 11.0
    c = np.array([-5.0, 5.0, 0.0, 8.0, -7.0])
    diff, lo, hi = compare.bootstrap_diff_ci(c, c[::-1] + 0.1)
    assert lo < 0 < hi
    # the same seed gives the same interval (reproducible tables)
    assert compare.bootstrap_diff_ci(a, c) == compare.bootstrap_diff_ci(a, c)


def test_seeds_needed_by_hand():
    a, b = np.array([1.0, 3.0]), np.array([0.0, 0.0])      # diff 2, var(a) = 2, var(b) = 0
    assert compare.seeds_needed(a, b) == math.ceil(1.959964 ** 2 * 2.0 / 4.0)
    assert compare.seeds_needed(a, a) is None


def test_compare_rows_markdown_and_files(tmp_path):
    runs = ([_row("t", "imap", s, 10.0 + s, [20.0 + s]) for s in range(3)]
            + [_row("t", "other", s, float(s), [1.0 * s]) for s in range(3)]
            + [_row("u", "other", s, float(s)) for s in range(3)])          # no ref on task u
    rows = compare.compare(runs, "imap")
    assert [(r["task"], r["entry"]) for r in rows] == [("t", "other")]
    assert rows[0]["diff"] == pytest.approx(-10.0) and rows[0]["decided"]
    absolute = compare.compare(runs[:6], "imap", metric="absolute")
    assert absolute[0]["diff"] == pytest.approx(-20.0)
    assert "| t | other - imap | 3 / 3 |" in compare.markdown(rows)
    first, second = tmp_path / "a.json", tmp_path / "b.json"
    first.write_text(json.dumps({"runs": runs}))
    second.write_text(json.dumps({"runs": [_row("t", "other", s, 10.0 + s) for s in range(3)]}))
    out = tmp_path / "cmp.md"
    assert compare.main([str(first), str(second), "--ref", "imap", "--md", str(out)]) == 0
    assert "| t | other - imap | 3 / 3 | 11.0 | 11.0 | 0.0 |" in out.read_text()   # b replaced a's entry
    with pytest.raises(SystemExit, match="at least two seeds"):
        compare.compare(runs[:4], "imap")
