"""experiments/eval_swings.py: the within/between spreads are read from eval.jsonl, a metric that
foretells the next change is found above the shuffled chance level, and noise is not."""
import json

import numpy as np
import pytest

from experiments import eval_swings
from imap_jax import read_jsonl


def _run(path, n=40, window=2):
    """A 2-seed run: seed 0's score jumps by `lead` (a logged metric) after each evaluation."""
    rng = np.random.default_rng(1)
    lead = rng.normal(size=n)
    noise = rng.normal(size=n)
    score0 = np.concatenate([[0.0], np.cumsum(10 * lead[:-1])])
    path.mkdir()
    rows, evals = [], []
    for k in range(n):
        it = (k + 1) * window
        for j in range(it - window + 1, it + 1):
            rows.append({"iteration": j, "env_steps": 100 * j, "time_s": 1.0 * j, "lead": float(lead[k]),
                         "noise": float(noise[k]), "train/episode_return": None,
                         "lead2_per_seed": [float(lead[k]), float(noise[k])], "lead2": 0.0})
        eps = score0[k] + np.array([-1.0, 1.0])                     # std 1 over 2 episodes
        evals.append({"iteration": it, "env_steps": 100 * it, "score": [float(score0[k]), 5.0],
                      "return": [eps.tolist(), [5.0, 5.0]]})
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (path / "eval.jsonl").write_text("".join(json.dumps(e) + "\n" for e in evals))
    return path, lead


def test_spreads_and_the_metric_that_leads(tmp_path):
    run, lead = _run(tmp_path / "run")
    evals = read_jsonl(run / "eval.jsonl")
    rows = read_jsonl(run / "metrics.jsonl")
    r = eval_swings.swings(evals, rows, seed=0, start=0, window=2, shuffles=200)
    assert r["evaluations"] == 40 and r["changes"] == 39 and r["episodes_per_eval"] == 2
    assert r["spread_within"] == pytest.approx(1.0)
    assert r["spread_between"] == pytest.approx(np.std(10 * lead[:-1]))
    assert r["correlations"]["lead"] == pytest.approx(1.0)
    assert r["correlations"]["lead2"] == pytest.approx(1.0)          # per-seed column, seed 0
    assert list(r["correlations"])[0] in ("lead", "lead2")
    assert abs(r["correlations"]["noise"]) < r["chance_max_r"] < 0.7
    assert "train/episode_return" not in r["correlations"]         # never logged
    # seed 1 reads its own per-seed column; its flat score has no change to correlate with
    r1 = eval_swings.swings(evals, rows, seed=1, start=0, window=2, shuffles=50)
    assert r1["spread_between"] == 0.0 and r1["correlations"] == {}


def test_from_cuts_early_evaluations_and_too_few_is_an_error(tmp_path):
    run, _ = _run(tmp_path / "run")
    evals = read_jsonl(run / "eval.jsonl")
    rows = read_jsonl(run / "metrics.jsonl")
    assert eval_swings.swings(evals, rows, start=100 * 2 * 31, window=2, shuffles=10)["evaluations"] == 10
    with pytest.raises(ValueError, match="need at least 4"):
        eval_swings.swings(evals, rows, start=100 * 2 * 38)


def test_main_writes_json_and_rejects_bad_input(tmp_path, capsys):
    run, _ = _run(tmp_path / "run")
    out = tmp_path / "o" / "swings.json"
    with open(run / "eval.jsonl", "a") as f:         # a running run: its last line half written
        f.write('{"iteration": 82, "env_st')
    assert eval_swings.main([str(run), "FROM=0", "WINDOW=2", "SHUFFLES=20", f"JSON={out}"]) == 0
    data = json.loads(out.read_text())
    assert [d["seed"] for d in data] == [0, 1]
    assert "seed 0: 40 evaluations" in capsys.readouterr().out
    assert eval_swings.main([str(run), "FORM=0"]) == 2
    assert "unknown option(s): FORM" in capsys.readouterr().err
    assert eval_swings.main([str(tmp_path)]) == 2
    assert "no eval.jsonl" in capsys.readouterr().err
