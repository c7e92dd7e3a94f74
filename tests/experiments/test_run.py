"""experiments/run.py without training: option parsing, budgets, the LLM skip, scores, and the
results -> report pipeline with the paper's numbers beside the measured ones."""
import json

import numpy as np
import pytest

from experiments import run


def test_parse_splits_experiment_options_from_config_overrides():
    opts, overrides = run.parse(["BUDGET=full", "ENVS=hopper_3x1", "LR=1e-4", "seeds=3"])
    assert opts == {"budget": "full", "envs": "hopper_3x1", "seeds": "3"}
    assert overrides == ["LR=1e-4"]
    with pytest.raises(SystemExit):
        run.parse(["BUDGET=huge"])


def test_budgets_follow_the_paper_for_full():
    full = run._budget_overrides("full", "halfcheetah_2x3", 5)
    assert "TOTAL_STEPS=10000000" in full and "SEEDS=5" in full
    assert "ACTOR=gru" not in full
    combat = run._budget_overrides("full", "zerg_10_vs_11", 5)
    assert "ACTOR=gru" in combat and "TOTAL_STEPS=10000000" in combat
    cpu = run._budget_overrides("cpu", "hopper_3x1", 3)
    assert cpu == ["SEEDS=3", "TOTAL_STEPS=1000000"]   # Appendix C defaults otherwise
    assert "ACTOR=gru" in run._budget_overrides("cpu", "protoss_5_vs_5", 3)
    reduced = run._budget_overrides("reduced", "protoss_5_vs_5", 2)
    assert "SEEDS=2" in reduced and any(o.startswith("TOTAL_STEPS=") for o in reduced)


def test_llm_entries_are_skipped_without_llm_url(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv(run.LLM_URL_VAR, raising=False)
    assert run.main(["judges", "ALGOS=imap_llm", f"OUT={tmp_path}"]) == 0
    out = capsys.readouterr().out
    assert out.count("JUDGE=llm needs LLM_URL") == 3 and "nothing ran" in out
    assert run.main(["judges", "ENVS=hopper_3x1", f"OUT={tmp_path}"]) == 2


def test_score_is_win_rate_on_combat_and_return_on_mamujoco():
    scores = {"return": np.array([[1.0, 3.0], [0.0, 0.0]]), "won": np.array([[1.0, 0.0], [1.0, 1.0]])}
    np.testing.assert_allclose(run.score_of(scores, "combat"), [50.0, 100.0])
    np.testing.assert_allclose(run.score_of(scores, "continuous"), [2.0, 0.0])


def test_results_and_table_carry_the_paper_numbers(tmp_path):
    rows = [{"env": "halfcheetah_2x3", "algo": algo, "seed": s, "final": 10.0 * s + i,
             "steps": [1, 2], "curve": [0.0, 10.0 * s + i]}
            for i, algo in enumerate(("sparse_mappo", "imap")) for s in range(3)]
    opts = {"budget": "reduced", "seeds": 3, "eval_episodes": 2, "overrides": []}
    path = tmp_path / "results.json"
    run.write_results(path, run.EXPERIMENTS["mamujoco"], opts, "make exp-mamujoco", rows)
    results = json.loads(path.read_text())
    assert results["budget"]["name"] == "reduced" and len(results["runs"]) == 6
    table = (tmp_path / "table.md").read_text()
    assert "10.0 ± 8.2" in table and "11.0 ± 8.2" in table     # measured mean ± std over seeds
    assert "1824.3 ± 181.5" in table and "3853.6 ± 359.0" in table   # the paper's
    assert (tmp_path / "curves.png").exists() and (tmp_path / "boxes.png").exists()


def test_keep_best_keeps_each_seeds_best_actor_and_episode_fields():
    best = {}
    run.keep_best(best, {"w": np.array([[1.0, 1.0], [1.0, 1.0]])}, np.array([5.0, 1.0]))
    run.keep_best(best, {"w": np.array([[2.0, 2.0], [2.0, 2.0]])}, np.array([3.0, 4.0]))
    np.testing.assert_array_equal(best["actor"]["w"], [[1.0, 1.0], [2.0, 2.0]])
    np.testing.assert_array_equal(best["score"], [5.0, 4.0])
    episodes = [{"return": np.array([[1.0, 2.0], [3.0, 4.0]]), "won": np.array([[0.0, 1.0], [1.0, 1.0]])}]
    absolute = {"return": np.arange(8.0).reshape(2, 4), "won": np.ones((2, 4))}
    fields = run.episode_fields(episodes, absolute, 1)
    assert fields == {"eval_returns": [[3.0, 4.0]], "absolute_returns": [4.0, 5.0, 6.0, 7.0],
                      "eval_won": [[1.0, 1.0]], "absolute_won": [1.0, 1.0, 1.0, 1.0]}
