"""The judge-agreement command: outcome tables, agreement figures, synthetic episodes, and an
end-to-end run of features vs llm against the fake chat server."""
import math
import re

import numpy as np
import pytest

from envs.combat import features as combat_features
from experiments import judge_agreement as ja

from fake_llm_server import FakeChatServer, answer


def test_outcomes_and_agreement_on_hand_made_labels():
    p1 = np.array([0.9, 0.1, 0.5, 0.8, 0.52, 0.2])
    p2 = np.array([1.0, 0.0, 0.9, 0.3, 0.5, 0.45])
    np.testing.assert_array_equal(ja.outcomes(p1), [0, 2, 1, 0, 1, 2])
    ag = ja.agreement(p1, p2)
    # both decisive: pairs 0, 1, 3; they agree on 0 and 1
    assert ag["both_decisive"] == 3
    assert ag["decisive_agreement"] == pytest.approx(2 / 3)
    assert ag["agreement"] == pytest.approx(3 / 6)  # 0 and 1 agree, 4 is a shared tie
    assert ag["table"].sum() == 6 and ag["table"][0, 0] == 1 and ag["table"][1, 1] == 1


def test_agreement_counts_shared_ties():
    p = np.array([0.5, 0.5, 1.0])
    ag = ja.agreement(p, p)
    assert ag["agreement"] == 1.0 and ag["decisive_agreement"] == 1.0
    assert ag["both_decisive"] == 1
    constant = ja.agreement(np.full(3, 0.5), p)
    assert math.isnan(constant["correlation"])


def test_synthetic_features_are_consistent():
    rng = np.random.default_rng(0)
    feats = ja.synthetic_features(rng, 5, 6, 200, max_steps=120, shields=True)
    f = combat_features.unpack(feats, 5, 6)
    assert feats.shape == (200, combat_features.num_features(5, 6))
    np.testing.assert_array_equal(f["ally_deaths"], (f["ally_health"] == 0).sum(-1))
    np.testing.assert_array_equal(f["enemy_deaths"], (f["enemy_health"] == 0).sum(-1))
    np.testing.assert_array_equal(f["won"], (f["enemy_deaths"] == 6) & (f["ally_deaths"] < 5))
    np.testing.assert_array_equal(f["lost"], (f["ally_deaths"] == 5) & (f["enemy_deaths"] < 6))
    assert np.all(f["ally_shield"] <= f["ally_health"]) and np.all(f["steps"] <= 120)
    assert 0 < f["won"].mean() < 1  # both outcomes occur
    np.testing.assert_array_equal(ja.sparse_returns(feats), f["won"] - f["lost"])


def test_sample_pairs_are_distinct():
    a, b = ja.sample_pairs(3, 500, np.random.default_rng(1))
    assert np.all(a != b) and set(a) == {0, 1, 2} and set(b) == {0, 1, 2}
    with pytest.raises(ValueError):
        ja.sample_pairs(1, 4, np.random.default_rng(1))


def test_rule_never_contradicts_features_on_synthetic_episodes(capsys):
    labels = ja.main(["--source", "synthetic", "--env", "zerg_5_vs_5", "--judges",
                      "rule,features", "--episodes", "64", "--pairs", "300"])
    rule, feats = ja.outcomes(labels["rule"]), ja.outcomes(labels["features"])
    # The same episodes and pairs as `main` draws them (seed 0).
    rng = np.random.default_rng(0)
    episodes = ja.synthetic_features(rng, 5, 5, 64, 200, shields=False)
    a, b = ja.sample_pairs(64, 300, rng)
    ra, rb = ja.sparse_returns(episodes[a]), ja.sparse_returns(episodes[b])
    # a won episode always scores above one not won (the win weight dominates); the rule also
    # ranks a draw or time-out (0) above a loss (-1), where features may judge otherwise
    with_win = (ra != rb) & (np.maximum(ra, rb) == 1.0)
    assert with_win.any() and np.all(rule[with_win] == feats[with_win])
    assert np.all(rule[with_win] != 1)
    out = capsys.readouterr().out
    assert "rule vs features: decisive agreement" in out


def test_features_vs_llm_end_to_end_with_a_fake_server(capsys):
    def sensible(body):
        prompt = body["messages"][0]["content"]
        first, second = [float(x) for x in re.findall(
            r"Total Remaining Health of Allies : ([0-9.]+)", prompt)]
        return answer("#1" if first >= second else "#2")

    with FakeChatServer(sensible) as server:
        labels = ja.main(["--source", "synthetic", "--env", "terran_5_vs_5", "--judges",
                          "features,llm", "--episodes", "16", "--pairs", "6",
                          "--llm-url", server.url, "--llm-model", "fake"])
    assert labels["llm"].shape == (6,)
    assert set(np.unique(labels["llm"])) <= {0.0, 0.5, 1.0}
    out = capsys.readouterr().out
    assert "features vs llm: decisive agreement" in out
    assert re.search(r"llm \(fake at .*\): .*llm_labels 6", out)


def test_agreement_where_the_reference_decides_counts_ties_half():
    ref = np.array([1.0, 0.0, 1.0, 0.5, 0.0, 1.0])
    p = np.array([0.9, 0.4, 0.5, 0.9, 0.7, 0.51])
    got = ja.agreement_where_decided(ref, p, n_boot=200)
    # ref decides 5 pairs: agree, agree, tie (half), disagree, agree (0.51 is on a's side)
    assert got["n"] == 5 and got["agreement"] == pytest.approx(3.5 / 5)
    assert got["ci_low"] <= got["agreement"] <= got["ci_high"]
    assert got["decisive_share"] == pytest.approx(3 / 5)
    lo, hi = ja.bootstrap_ci(np.ones(10))
    assert lo == hi == 1.0 and all(math.isnan(x) for x in ja.bootstrap_ci(np.array([])))


def test_llm_forms_become_judges_on_the_same_pairs(tmp_path, capsys):
    def first_wins(body):
        return answer("#1", {"1": -0.1, "2": -2.5})

    out = tmp_path / "agreement.json"
    with FakeChatServer(first_wins) as server:
        labels = ja.main(["--source", "synthetic", "--env", "terran_5_vs_5", "--judges",
                          "rule,llm", "--episodes", "16", "--pairs", "5", "--llm-form", "chat",
                          "--llm-on-tie", "half", "--llm-url", server.url, "--llm-model", "fake",
                          "--json", str(out)])
    assert set(labels) == {"rule", "llm:chat"}
    np.testing.assert_allclose(labels["llm:chat"], 0.5, atol=1e-6)  # both orders cancel
    text = capsys.readouterr().out
    assert "position bias: P(first) - P(second) +0.8" in text
    import json

    data = json.loads(out.read_text())
    summary = data["judges"]["llm:chat"]
    assert summary["order_consistency"] == 0.0 and summary["form"] == "chat"
    assert "vs_rule_where_it_decides" in summary and data["pairs"] == 5
    with pytest.raises(SystemExit):
        ja.parse_args(["--judges", "rule,llm", "--llm-form", "sonnet"])
