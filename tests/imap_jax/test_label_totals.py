"""`host.label_totals` and `python -m imap_jax labels RUN=`: what a run's preference labels came
to, read from metrics.jsonl rows (no compile: the rows are written here)."""
import json

import pytest

from imap_jax import cli, host


def _rows():
    """Three iterations, two seeds: seed 0 labelled from iteration 2, seed 1 never; a host judge
    answered 3 + 4 pairs and gave 1 + 0 the rule label (one "similar" answer, one failed request)."""
    judge = [dict(llm_labels=0, fallbacks=0, ties=0, errors=0, retries=0, wall_s=0.0, latency_mean_s=0.0, cache_hit_rate=0.0),
             dict(llm_labels=3, fallbacks=1, ties=1, errors=0, retries=2, wall_s=1.5, latency_mean_s=0.2, cache_hit_rate=0.0),
             dict(llm_labels=4, fallbacks=1, ties=0, errors=1, retries=0, wall_s=2.5, latency_mean_s=0.4, cache_hit_rate=0.5)]
    valid = [[0.0, 0.0], [4.0, 0.0], [2.0, 0.0]]
    acc = [None, 0.5, 1.0]
    return [{"iteration": i + 1, "env_steps": 64 * (i + 1), "rm/valid_pairs": sum(v) / 2,
             "rm/valid_pairs_per_seed": v, "rm/pref_acc": a, **{"judge/" + k: x for k, x in j.items()}}
            for i, (v, a, j) in enumerate(zip(valid, acc, judge))]


def test_label_totals_per_seed_and_judge_sums():
    t = host.label_totals(_rows())
    assert t["iterations"] == 3
    assert t["valid_pairs_mean"] == [2.0, 0.0]
    assert t["first_labelled_iteration"] == [2, None] and t["first_labelled_env_steps"] == [128, None]
    assert t["pref_acc_first"] == pytest.approx(0.75) and t["pref_acc_last"] == pytest.approx(0.75)
    j = t["judge"]
    assert (j["llm_labels"], j["fallbacks"], j["ties"], j["errors"], j["retries"]) == (7, 2, 1, 1, 2)
    assert j["pairs"] == 9 and j["fallback_rate"] == pytest.approx(2 / 9)
    assert j["wall_s"] == pytest.approx(4.0)
    assert j["latency_median_s"] == pytest.approx(0.3)   # rows that answered a request only
    assert j["cache_hit_rate"] == pytest.approx(0.5 / 3)


def test_label_totals_without_reward_model_or_judge():
    assert host.label_totals([{"iteration": 1, "env_steps": 64, "train/episode_return": 1.0}]) is None
    rows = [{k: v for k, v in r.items() if not k.startswith("judge/")} for r in _rows()]
    t = host.label_totals(rows)
    assert "judge" not in t and t["first_labelled_iteration"] == [2, None]


def test_labels_command_reads_a_run_dir(tmp_path, capsys):
    (tmp_path / host.METRICS_FILE).write_text("\n".join(json.dumps(r) for r in _rows()) + "\n{torn")
    assert cli.main(["labels", f"RUN={tmp_path}"]) == 0
    assert json.loads(capsys.readouterr().out) == json.loads(json.dumps(host.label_totals(_rows())))
    assert cli.main(["labels", f"RUN={tmp_path / 'missing'}"]) == 2
    assert "not found" in capsys.readouterr().err
    assert cli.main(["labels"]) == 2


def test_read_jsonl_drops_a_torn_last_line_and_names_a_bad_one(tmp_path):
    path = tmp_path / host.METRICS_FILE
    path.write_text('{"iteration": 1}\n\n{"iteration": 2}\n{"iter')
    assert host.read_jsonl(path) == [{"iteration": 1}, {"iteration": 2}]
    assert host._read_rows(path, upto=1) == [{"iteration": 1}]
    path.write_text('{"iteration": 1}\n{"iter\n{"iteration": 3}\n')
    with pytest.raises(ValueError, match="line 2 is not JSON"):
        host.read_jsonl(path)
