"""The LLM judge against a scripted fake server: prompt, parsing, soft labels, every failure path
(refused connection, 5xx then success, timeouts, verbose answers, #0, missing logprobs,
disconnects, garbage), the disk cache, JUDGE=llm built from the Config keys, and IMAP-LLM
training iterations through a server that refuses, fails, times out and talks garbage."""
import json
import math
import re
import time
from types import SimpleNamespace

import numpy as np
import pytest

from envs.combat import features as combat_features
from imap_jax.config import Config
from imap_jax.judges import llm, llm_client, llm_prompt, registry
from imap_jax.judges.llm import LLMJudge
from imap_jax.judges.llm_prompt import ScenarioInfo

from fake_llm_server import FakeChatServer, answer, disconnect, error, free_port, raw, slow

TERRAN = ScenarioInfo("terran_2_vs_2", "terran", 2, 2, combat_features.RACE_UNITS["terran"])
PROTOSS = ScenarioInfo("protoss_2_vs_2", "protoss", 2, 2, combat_features.RACE_UNITS["protoss"])
SOFT = {"1": math.log(0.7), "2": math.log(0.2), "0": math.log(0.1)}  # "first is better"
SOFT_SECOND = {"1": math.log(0.2), "2": math.log(0.7), "0": math.log(0.1)}


def episode(ally_health, enemy_health, steps=40, ally_types=(0, 1), enemy_types=(0, 1),
            shields=(0.0, 0.0)):
    """`[F]` features of a 2 vs 2 episode (`envs.combat.features` layout)."""
    ally_health, enemy_health = np.asarray(ally_health), np.asarray(enemy_health)
    won = float((enemy_health == 0).all())
    return np.concatenate([
        ally_types, ally_health, shields, enemy_types, enemy_health, (0.0, 0.0),
        [(ally_health == 0).sum(), (enemy_health == 0).sum(), steps,
         float((ally_health == 0).all()) * (1 - won), won]]).astype(np.float32)


GOOD = episode((0.9, 0.8), (0.0, 0.0), steps=30)
BAD = episode((0.0, 0.1), (0.6, 0.0), steps=60)
MEH = episode((0.5, 0.0), (0.2, 0.0), steps=45)


def batch(*pairs):
    """`(features_a [P, F], features_b [P, F], returns_a [P], returns_b [P])`, sparse returns."""
    fa = np.stack([a for a, _ in pairs])
    fb = np.stack([b for _, b in pairs])
    ret = combat_features.sparse_return  # won +1, lost -1, else 0
    return fa, fb, ret(fa), ret(fb)


def make_judge(url, **kwargs):
    settings = dict(concurrency=1, timeout_s=2.0, max_retries=2, backoff_s=0.01,
                    batch_timeout_s=20.0)
    settings.update(kwargs)
    return LLMJudge(url, "fake-model", TERRAN, **settings)


def ally_health_totals(body):
    """What a sensible judge reads: the two trajectories' total allied health."""
    prompt = body["messages"][0]["content"]
    return [float(x) for x in re.findall(r"Total Remaining Health of Allies : ([0-9.]+)", prompt)]


def sensible(body):
    """Prefers the trajectory with more allied health, with soft logprobs."""
    first, second = ally_health_totals(body)
    return answer("#1" if first > second else "#2", SOFT if first > second else SOFT_SECOND)


# -- prompt ----------------------------------------------------------------------------------------

def test_prompt_follows_the_paper_template():
    s_good, s_bad = llm_prompt.summarize(GOOD, TERRAN), llm_prompt.summarize(BAD, TERRAN)
    prompt = llm_prompt.build_prompt(s_good, s_bad, TERRAN)
    for line in ("- Scenario : terran_2_vs_2",
                 "- Allied Team Agent Configuration : one Marine and one Marauder.",
                 "- Enemy Team Agent Configuration : one Marine and one Marauder.",
                 "1) Allied Agents Health : 0.900, 0.800",
                 "2) Enemy Agents Health : 0.600, 0.000",
                 "3) Number of Allied Deaths : 1",
                 "4) Number of Enemy Deaths : 1",
                 "5) Total Remaining Health of Allies : 1.700",
                 "2. Total Number of Steps : 60",
                 "output #1", "output #2", "please output #0",
                 "Omit detailed explanations and just provide the answer."):
        assert line in prompt, line
    assert prompt.index("[Trajectory 1]") < prompt.index("0.900, 0.800") < prompt.index(
        "[Trajectory 2]") < prompt.index("0.000, 0.100")
    assert "Shields" not in prompt  # terran units have none

    other_mix = episode((1.0, 1.0), (0.0, 0.0), ally_types=(2, 2), enemy_types=(2, 2))
    protoss = llm_prompt.build_prompt(llm_prompt.summarize(GOOD, PROTOSS),
                                     llm_prompt.summarize(other_mix, PROTOSS), PROTOSS)
    assert "drawn anew for each trajectory" in protoss
    assert "0. Allied Team Agent Configuration : one Stalker and one Zealot" in protoss
    assert "0. Allied Team Agent Configuration : two Colossi" in protoss
    assert "Allied Agents Shields" in protoss


def test_cache_key_depends_on_model_order_and_content():
    judge = make_judge("http://127.0.0.1:1")
    s_good, s_bad = llm_prompt.summarize(GOOD, TERRAN), llm_prompt.summarize(BAD, TERRAN)
    key = judge.cache_key(s_good, s_bad)
    assert key == judge.cache_key(llm_prompt.summarize(GOOD.copy(), TERRAN), s_bad)
    assert key != judge.cache_key(s_bad, s_good)
    assert key != LLMJudge("http://127.0.0.1:1", "other", TERRAN).cache_key(s_good, s_bad)


def test_chat_url_accepts_base_v1_and_full_endpoint():
    for url in ("http://h:8000", "http://h:8000/", "http://h:8000/v1",
                "http://h:8000/v1/chat/completions"):
        assert llm_client.chat_url(url) == "http://h:8000/v1/chat/completions"


# -- parsing ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("text, expected", [
    ("#1", 0), ("#2", 1), ("#0", 2), ("# 2", 1), ("#2\n\nTrajectory 2 kept more units.", 1),
    ("Looking at both, the answer is #1.", 0), ("#1 ... on reflection #1", 0),
    ("#1 or #2", None), ("Trajectory 1 is better", None), ("#12", None), ("", None),
])
def test_parse_text(text, expected):
    assert llm_prompt.parse_text(text) == expected


def test_parse_logprobs_reads_the_answer_position_only():
    prefilled = answer("#1", SOFT)["body"]["choices"][0]
    np.testing.assert_allclose(llm_prompt.parse_logprobs(prefilled, prefilled=True),
                               [0.7, 0.2, 0.1])
    # without the pre-fill the digit must follow a leading "#"
    hashed = {"logprobs": {"content": [
        {"token": "#", "logprob": 0.0, "top_logprobs": [{"token": "#", "logprob": 0.0}]},
        {"token": "2", "logprob": -0.1, "top_logprobs": [
            {"token": "2", "logprob": math.log(0.6)}, {"token": " 2", "logprob": math.log(0.2)},
            {"token": "1", "logprob": math.log(0.1)}, {"token": "The", "logprob": -3.0}]}]}}
    np.testing.assert_allclose(llm_prompt.parse_logprobs(hashed, prefilled=False),
                               [0.1 / 0.9, 0.8 / 0.9, 0.0])
    verbose = answer("Trajectory 1", {"Trajectory": -0.1, "1": -3.0})["body"]["choices"][0]
    assert llm_prompt.parse_logprobs(verbose, prefilled=True) is None
    assert llm_prompt.parse_logprobs({"message": {"content": "#1"}}, prefilled=True) is None


# -- labels ----------------------------------------------------------------------------------------

def test_soft_labels_average_both_orders():
    with FakeChatServer(sensible) as server:
        judge = make_judge(server.url, concurrency=4)
        p, valid, stats = judge.judge(*batch((GOOD, BAD), (BAD, GOOD), (GOOD, MEH)))
    # a better: 0.7 in both orders, tie 0.1 -> p = 0.7 + 0.05
    np.testing.assert_allclose(p, [0.75, 0.25, 0.75], atol=1e-6)
    assert valid.all()
    assert stats["llm_labels"] == 3 and stats.get("fallbacks", 0) == 0
    assert stats["prompts"] == 4  # (GOOD, BAD) and (BAD, GOOD) share their two prompts
    assert stats["logprob_answers"] == 4 and len(server.requests) == 4
    body = server.requests[0]
    assert body["model"] == "fake-model" and body["temperature"] == 0.0
    assert body["messages"][-1] == {"role": "assistant", "content": "#"}
    assert body["logprobs"] is True and body["top_logprobs"] >= 3
    assert body["chat_template_kwargs"] == {"enable_thinking": False}


def test_position_bias_cancels():
    with FakeChatServer([answer("#1", SOFT)]) as server:  # always says "the first one"
        p, _, stats = make_judge(server.url).judge(*batch((GOOD, BAD)))
    assert p[0] == pytest.approx(0.5, abs=1e-6) and stats["llm_labels"] == 1


def test_refused_connection_falls_back_fast_and_marks_the_server_down():
    judge = make_judge(f"http://127.0.0.1:{free_port()}")
    start = time.monotonic()
    pairs = batch((GOOD, BAD), (BAD, GOOD), (MEH, MEH))
    p, valid, stats = judge.judge(*pairs)
    assert time.monotonic() - start < 2.0
    np.testing.assert_array_equal(p, [1.0, 0.0, 0.5])  # the rule labels (returns compared)
    assert valid.all()
    assert stats["fallbacks"] == 3 and stats.get("llm_labels", 0) == 0
    # 3 distinct prompts ((MEH, MEH) is one prompt in both orders): the first tries
    # 1 + max_retries times, then the server counts as down and the other 2 fail fast
    assert stats["prompts"] == 3
    assert stats["error_connection"] == 3 and stats["retries"] == 2
    assert stats["server_down"] == 2


def test_fallbacks_reach_the_training_log():
    """The host loop logs the judge's counters of each call beside the iteration's metrics."""
    from imap_jax.judges.base import Judge
    from imap_jax.host import host_judge_metrics

    judge = make_judge(f"http://127.0.0.1:{free_port()}")
    judge(*batch((GOOD, BAD), (BAD, GOOD)))
    logged = host_judge_metrics(Judge(judge, host=True), num_seeds=3)
    assert logged["judge/fallbacks"].shape == (3,)
    np.testing.assert_array_equal(logged["judge/fallbacks"], [2.0, 2.0, 2.0])
    np.testing.assert_array_equal(logged["judge/fallback_rate"], [1.0, 1.0, 1.0])
    # the first prompt's 3 refused tries; the second fails fast (server down), sends nothing
    np.testing.assert_array_equal(logged["judge/errors"], [3.0, 3.0, 3.0])
    assert host_judge_metrics(Judge(lambda *a: None, host=True), num_seeds=3) == {}


def test_server_errors_are_retried_until_success():
    script = [error(500), error(503), answer("#1", SOFT)]
    with FakeChatServer(script) as server:
        p, valid, stats = make_judge(server.url, both_orders=False).judge(*batch((BAD, GOOD)))
    assert p[0] == pytest.approx(0.75) and valid[0]  # the LLM's answer, not the rule's 0
    assert stats["error_http_5xx"] == 2 and stats["retries"] == 2 and stats["http_calls"] == 3
    assert stats["llm_labels"] == 1


def test_client_errors_are_not_retried():
    with FakeChatServer([error(400)]) as server:
        p, _, stats = make_judge(server.url, both_orders=False).judge(*batch((BAD, GOOD)))
    assert len(server.requests) == 1 and stats["error_http_4xx"] == 1
    assert p[0] == 0.0 and stats["fallbacks"] == 1


def test_timeouts_retry_then_fall_back():
    with FakeChatServer([slow(1.0, answer("#1"))]) as server:
        judge = make_judge(server.url, both_orders=False, timeout_s=0.2, max_retries=1)
        p, _, stats = judge.judge(*batch((BAD, GOOD)))
    assert stats["error_timeout"] == 2 and stats["retries"] == 1
    assert p[0] == 0.0 and stats["fallbacks"] == 1
    with FakeChatServer([slow(1.0, answer("#1")), answer("#2")]) as server:
        judge = make_judge(server.url, both_orders=False, timeout_s=0.2, max_retries=1)
        p, _, stats = judge.judge(*batch((GOOD, BAD)))
    assert stats["error_timeout"] == 1 and p[0] == 0.0 and stats["llm_labels"] == 1


def test_slow_batches_are_cut_at_the_batch_timeout():
    with FakeChatServer([slow(2.0, answer("#1"))]) as server:
        judge = make_judge(server.url, concurrency=2, timeout_s=5.0, batch_timeout_s=0.3)
        start = time.monotonic()
        p, _, stats = judge.judge(*batch((GOOD, BAD), (BAD, GOOD)))
        elapsed = time.monotonic() - start
        judge.close()
    assert elapsed < 1.5
    np.testing.assert_array_equal(p, [1.0, 0.0])
    assert stats["fallbacks"] == 2 and stats["error_batch_timeout"] == 2


def test_disconnect_mid_response_is_retried():
    with FakeChatServer([disconnect(), answer("#2", SOFT_SECOND)]) as server:
        p, _, stats = make_judge(server.url, both_orders=False).judge(*batch((GOOD, BAD)))
    assert stats["error_disconnect"] == 1 and stats["retries"] == 1
    assert p[0] == pytest.approx(0.25) and stats["llm_labels"] == 1


def test_garbage_replies_fall_back():
    with FakeChatServer([raw(200, b"<html>bad gateway</html>")]) as server:
        p, _, stats = make_judge(server.url, both_orders=False).judge(*batch((GOOD, BAD)))
    assert stats["error_bad_json"] == 3 and p[0] == 1.0 and stats["fallbacks"] == 1
    with FakeChatServer([raw(200, b'{"choices": []}')]) as server:
        p, _, stats = make_judge(server.url, both_orders=False).judge(*batch((BAD, GOOD)))
    assert stats["error_bad_reply"] == 1 and p[0] == 0.0 and stats["fallbacks"] == 1


def test_verbose_answers_are_parsed_or_rejected():
    verbose = "Looking at both, Trajectory 2 keeps more allies alive, so the answer is #2."
    with FakeChatServer([answer(verbose, {"Looking": -0.1, "1": -4.0})]) as server:
        p, _, stats = make_judge(server.url, both_orders=False).judge(*batch((GOOD, BAD)))
    assert p[0] == 0.0 and stats["text_answers"] == 1 and stats["llm_labels"] == 1
    rambling = "If trajectory 1 is better I output #1, otherwise #2."
    with FakeChatServer([answer(rambling)]) as server:
        p, _, stats = make_judge(server.url, both_orders=False).judge(*batch((GOOD, BAD)))
    assert stats["error_unparsed"] == 1 and stats["fallbacks"] == 1 and p[0] == 1.0
    assert len(server.requests) == 1  # a deterministic answer is not asked again


def test_missing_logprobs_fall_back_to_the_text():
    with FakeChatServer([answer("1")]) as server:  # pre-fill honoured, no logprobs sent
        p, _, stats = make_judge(server.url).judge(*batch((BAD, GOOD)))
    # "#1" in both orders: position bias only, p = 0.5 from two hard answers
    assert stats["text_answers"] == 2 and stats.get("logprob_answers", 0) == 0
    assert p[0] == 0.5 and stats["llm_labels"] == 1
    with FakeChatServer(lambda body: answer("#1" if ally_health_totals(body)[0] > 1 else "#2")) \
            as server:
        p, _, _ = make_judge(server.url).judge(*batch((GOOD, BAD)))
    assert p[0] == 1.0


def test_similar_answers_follow_the_tie_policy():
    with FakeChatServer([answer("#0")]) as server:
        p, valid, stats = make_judge(server.url).judge(*batch((GOOD, BAD)))
        assert p[0] == 1.0 and stats["ties"] == 1 and stats["fallbacks"] == 1  # the paper
        p, valid, stats = make_judge(server.url, on_tie="half").judge(*batch((GOOD, BAD)))
        assert p[0] == 0.5 and valid[0] and stats["llm_labels"] == 1


def test_empty_slots_and_broken_features_never_reach_the_server_or_crash():
    empty = np.zeros_like(GOOD)  # an unfilled episode slot: 0 steps
    broken = GOOD.copy()
    broken[0], broken[2] = 7.0, np.nan  # type index out of range, NaN health
    with FakeChatServer(sensible) as server:
        p, _, stats = make_judge(server.url).judge(*batch((empty, GOOD), (broken, BAD)))
    assert stats["empty"] == 1 and stats["fallbacks"] == 1 and stats["llm_labels"] == 1
    assert p[0] == 0.0  # rule: the empty slot (no win) loses to a win
    assert len(server.requests) == 2  # only the broken-but-real pair, both orders
    summary = llm_prompt.summarize(broken, TERRAN)
    assert summary["ally_types"][0] == "medivac" and summary["ally_health"][0] == 0.0


def test_cache_on_disk_serves_repeated_pairs(tmp_path):
    cache = str(tmp_path / "judge_cache.jsonl")
    pairs = batch((GOOD, BAD), (MEH, BAD))
    with FakeChatServer(sensible) as server:
        p1, _, s1 = make_judge(server.url, cache_path=cache).judge(*pairs)
        assert s1["cache_hit_rate"] == 0.0 and len(server.requests) == 4
        again = make_judge(server.url, cache_path=cache)  # a new process reads the file
        p2, _, s2 = again.judge(*pairs)
        assert len(server.requests) == 4 and s2["cache_hits"] == 4
        assert s2["cache_hit_rate"] == 1.0
        np.testing.assert_array_equal(p1, p2)
        swapped, _, s3 = again.judge(pairs[1], pairs[0], pairs[3], pairs[2])
        assert s3["cache_hit_rate"] == 1.0
        np.testing.assert_allclose(swapped, 1.0 - p1, atol=1e-6)
        other = LLMJudge(server.url, "another-model", TERRAN, cache_path=cache, concurrency=1)
        other.judge(*pairs)
        assert len(server.requests) == 8
    with open(cache, "a") as fh:
        fh.write('{"key": "truncated')  # a run killed mid-write
    assert len(llm_client.JudgeCache(cache)) == 8


def test_judge_llm_is_built_from_the_config_keys(monkeypatch, tmp_path):
    env = SimpleNamespace(name="terran_2_vs_2", race="terran", num_allies=2, num_enemies=2,
                          unit_type_names=combat_features.RACE_UNITS["terran"])
    monkeypatch.setenv("LLM_URL", f"http://127.0.0.1:{free_port()}")  # nothing listens
    monkeypatch.setenv("LLM_MODEL", "qwen3-test")
    monkeypatch.delenv("LLM_CACHE", raising=False)
    config = Config(env="terran_5_vs_5", judge="llm", ties="drop", out_dir=str(tmp_path),
                    llm_timeout_s=5.0)
    judge = registry.get_judge("llm", env, config)
    assert judge.host
    p, valid = judge.fn(*batch((GOOD, BAD), (MEH, BAD)))
    # server down: rule labels; equal returns (both undecided) are dropped with TIES=drop
    np.testing.assert_array_equal(p, [1.0, 0.5])
    np.testing.assert_array_equal(valid, [True, False])
    assert judge.fn.model == "qwen3-test" and judge.fn.last_stats["fallbacks"] == 2
    assert judge.fn.url == llm_client.chat_url(config.llm_url)
    assert judge.fn.cache.path == str(tmp_path / llm.CACHE_FILE)
    assert (judge.fn.concurrency, judge.fn.timeout_s) == (llm.SETTINGS["llm_concurrency"][1], 5.0)
    logged = llm.judge_metrics(judge.fn.last_stats)
    assert logged["judge/fallback_rate"] == 1.0 and logged["judge/llm_labels"] == 0.0
    memory_only = registry.get_judge("llm", env, config.replace(llm_cache=llm.LLM_CACHE_OFF))
    assert memory_only.fn.cache.path is None
    with pytest.raises(ValueError, match="combat env"):
        llm.judge_factory(SimpleNamespace(name="halfcheetah_2x3"), config)


# -- IMAP-LLM training through faults --------------------------------------------------------------

GARBAGE = [raw(200, b"<html>bad gateway</html>"), raw(200, b'{"choices": []}'),
           answer("If trajectory 1 is better I output #1, otherwise #2."), disconnect()]
# what the server does during each training iteration, and the error kinds that may show
PHASES = [("refuses connections", {"error_connection"}),
          ("answers 500", {"error_http_5xx"}),
          ("times out", {"error_timeout"}),
          ("answers garbage", {"error_bad_json", "error_bad_reply", "error_unparsed", "error_disconnect"}),
          ("recovered", set())]


@pytest.mark.long
def test_imap_llm_trains_through_server_faults_and_counts_every_fallback(tmp_path, monkeypatch):
    """Real IMAP-LLM iterations (collect -> LLM judge over HTTP -> learn, `host.run`) while the
    fake server refuses, answers 500, times out, sends garbage, then recovers: the run never
    stops, and in each faulty iteration every pair falls back to the rule label and is counted
    in `judge/fallbacks` (nothing was answered yet, so no pair can come from the cache)."""
    from imap_jax import host

    server = FakeChatServer([error(500)])
    built = []

    def llm_with_short_waits(env, config):   # the real factory; retries and the down mark kept short
        judge = llm.judge_factory(env, config)
        judge.fn.backoff_s, judge.fn.down_cooldown_s = 0.01, 0.0
        built.append(judge.fn)
        return judge

    def phase(iteration):
        name = PHASES[iteration][0]
        if name == "refuses connections":
            server.stop_listening()
        elif not server.listening:
            server.listen_again()
        server.script = {"answers 500": [error(500)], "times out": [slow(1.0, answer("#1"))],
                         "answers garbage": lambda body: GARBAGE[len(server.requests) % len(GARBAGE)],
                         "recovered": sensible}.get(name, server.script)

    stats = []

    def on_chunk(state, done):
        stats.append(dict(built[0].last_stats))
        if done < len(PHASES):
            phase(done)

    monkeypatch.setitem(registry.JUDGES, "llm", llm_with_short_waits)
    config = Config(env="terran_5_vs_5", algo="imap", judge="llm", num_envs=2, rollout_len=8,
                    minibatch_size=16, epochs=1, hidden=8, rm_hidden=8, rm_steps=1, rm_pairs=4,
                    total_steps=len(PHASES) * 16, chunk_iters=1, ckpt_every=100,
                    env_options=(("episode_length", 4),), out_dir=str(tmp_path),
                    llm_url=server.url, llm_model="fake-model", llm_concurrency=4, llm_timeout_s=0.25)
    pairs = config.seeds * config.rm_steps * config.rm_pairs
    with server:
        phase(0)
        summary = host.run(config, tmp_path / "run", progress=False, on_chunk=on_chunk)
    built[0].close()
    rows = [json.loads(line) for line in (tmp_path / "run" / host.METRICS_FILE).read_text().splitlines()]
    assert summary["iterations"] == len(rows) == len(stats) == len(PHASES)
    assert all(row["finite"] == 1.0 for row in rows)
    for (name, kinds), row, st in zip(PHASES, rows, stats):
        errors = {k for k, v in st.items() if k.startswith("error_") and v}
        if kinds:
            assert row["judge/fallbacks"] == pairs and row["judge/llm_labels"] == 0, (name, row)
            assert row["judge/fallback_rate"] == 1.0 and st.get("cache_hits", 0) == 0
            # every prompt sent failed at least once, with this phase's kinds of failure only
            assert errors and errors <= kinds, (name, errors)
            assert row["judge/errors"] >= st["prompts"] > 0
        else:
            assert row["judge/fallbacks"] == 0 and row["judge/llm_labels"] == pairs, (name, row)
            assert not errors and row["judge/errors"] == 0
    # summary.json's label totals: the log's per-iteration counters add up to the judge's own sums
    totals = summary["labels"]["judge"]
    for name in ("llm_labels", "fallbacks", "retries"):
        assert totals[name] == built[0].totals.get(name, 0), name
    assert totals["pairs"] == len(PHASES) * pairs and 0 < totals["fallback_rate"] < 1
    saved = json.loads((tmp_path / "run" / host.CONFIG_FILE).read_text())
    assert (saved["llm_url"], saved["llm_model"], saved["llm_timeout_s"]) == (server.url, "fake-model", 0.25)
