"""The `llm` preference judge: the paper's Appendix B.2 prompt sent to a local chat server.

Host side, between compiled training chunks: numpy in, numpy out.

    judge = LLMJudge.from_env(env)                   # $LLM_URL, $LLM_MODEL or the defaults
    p, valid, stats = judge.judge(feat_a, feat_b, ret_a, ret_b)    # [P, F], [P, F], [P], [P]

For each pair it builds the prompt (`llm_prompt`: scenario, both teams' unit configurations,
each trajectory's final state and length) in both orders, POSTs them (`llm_client`) to an
OpenAI-compatible `/v1/chat/completions` (vLLM, llama.cpp `llama-server`, Ollama, SGLang), and
reads the answer:

- the assistant turn is pre-filled with `#`, so the first generated token is the digit; when the
  server returns `top_logprobs`, the probabilities of `1`, `2` and `0` give a soft answer;
- otherwise the text is parsed for `#1` / `#2` / `#0` (one distinct digit, else nonsense).

The two orders are averaged (cancelling position bias) into (a better, b better, tie) and
`p = a + tie / 2`. When the tie dominates and `on_tie="rule"` (the paper's choice), or when the
server is down, slow, or answers nonsense for both orders, the pair gets the rule label
(returns compared) and is counted in `stats`. Training never stops because of the judge.

The prompt form (`form`, `imap_jax.judges.llm_forms`) is the paper's chat prompt by default;
Gemma 3 270M (a model name such as `gemma3-270m`) gets the per-episode `rating` form, where each
episode is rated 0-9 on its own and a pair compares the expected ratings (measured in
experiments/results/judges_gemma/).

Answers are cached on disk (JSON lines), keyed by model, prompt version, scenario and the two
trajectory summaries, so a pair seen again costs nothing. Requests run concurrently on a bounded
thread pool, each with a timeout and retries with exponential backoff; after a refused
connection the server is considered down for `down_cooldown_s` and requests fail fast.

`JUDGE=llm` builds it with `judge_factory` from the keys `LLM_URL`, `LLM_MODEL`, `LLM_CACHE`,
`LLM_CONCURRENCY`, `LLM_TIMEOUT_S`, `LLM_FORM` (`judges.settings.JudgeSettings`: a key not given
takes the environment variable of the same name, else its default, once, in the Config).
"""
from __future__ import annotations

import concurrent.futures
import hashlib
import json
import os
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np

from imap_jax.judges.base import Judge, rule_labels
from imap_jax.judges.llm_client import (
    RETRYABLE, JudgeCache, JudgeRequestError, chat_url, completions_url, post_json,
)
from imap_jax.judges.llm_forms import (
    RATING_TIE, default_form, expected_rating, get_form, rating_label,
)
from imap_jax.judges.llm_prompt import (
    PREFILL, PROMPT_VERSION, ScenarioInfo, parse_logprobs, parse_text, summarize,
)
# the LLM_* keys' defaults and environment variables (JudgeSettings), named here too
from imap_jax.judges.settings import (  # noqa: F401
    CACHE_FILE, DEFAULT_MODEL, DEFAULT_URL, LLM_CACHE_OFF, SETTINGS, JudgeSettings,
)



def _rule_half(returns_a, returns_b):
    """The default fallback: rule labels, equal returns kept at 0.5 (`ties="half"`)."""
    return rule_labels(returns_a, returns_b, "half")


@dataclass
class _Answer:
    """Outcome of one prompt (one order of one pair)."""

    probs: Optional[np.ndarray]  # [len(form.answers)], None when failed
    counts: Dict[str, int] = field(default_factory=dict)
    latency_s: float = 0.0


class LLMJudge:
    """Host-side LLM preference judge; see the module docstring.

    Args:
      url: server base URL (`LLM_URL`), e.g. `http://127.0.0.1:8000` for vLLM.
      model: model name the server knows (`LLM_MODEL`); part of the cache key.
      scenario: what the prompt says about the scenario.
      cache_path: JSON-lines answer cache, None for memory only.
      concurrency: most requests in flight.
      timeout_s: per request (connect and each read).
      max_retries: retries of a failed request (retryable kinds only), backoff doubling from
        `backoff_s`.
      batch_timeout_s: wall-clock limit of one `judge` call; unanswered pairs fall back.
      max_tokens: generation limit; the answer is the first token, a few more let verbose
        servers finish `#1`; None: 4 for the chat form, 1 for completion forms (whose prompt
        ends right before the digit: every further token only costs time).
      logprobs: ask for `top_logprobs` to get soft answers.
      prefill: pre-fill the assistant turn with `#` (llama-server does this by default; vLLM via
        `continue_final_message`, sent too).
      both_orders: ask (a, b) and (b, a) and average, cancelling position bias.
      on_tie: `"rule"` (the paper: a `#0` answer keeps the rule label) or `"half"` (label 0.5).
      extra_body: merged into each request; the default turns Qwen3's thinking off (chat
        forms; none for completion forms).
      form: prompt form, a name in `llm_forms.FORMS` (`chat`, `completion`, `fewshot`,
        `rating`); None: `llm_forms.default_form(model)` (`rating` for Gemma 3 270M, else `chat`).
      down_cooldown_s: after a refused connection, fail fast for this long.
      fallback: `(returns_a [P], returns_b [P]) -> (p [P], valid [P])`; default the rule labels
        with equal returns kept at 0.5 (`ties="half"`).
    """

    def __init__(
        self,
        url: str,
        model: str,
        scenario: ScenarioInfo,
        *,
        cache_path: Optional[str] = None,
        concurrency: int = 8,
        timeout_s: float = 30.0,
        max_retries: int = 2,
        backoff_s: float = 0.5,
        batch_timeout_s: Optional[float] = 600.0,
        max_tokens: Optional[int] = None,
        logprobs: bool = True,
        prefill: bool = True,
        both_orders: bool = True,
        on_tie: str = "rule",
        extra_body: Optional[dict] = None,
        down_cooldown_s: float = 30.0,
        fallback: Optional[Callable[[np.ndarray, np.ndarray],
                                    Tuple[np.ndarray, np.ndarray]]] = None,
        form: Optional[str] = None,
    ):
        if on_tie not in ("rule", "half"):
            raise ValueError(f"on_tie must be 'rule' or 'half', got {on_tie!r}")
        if concurrency < 1:
            raise ValueError(f"concurrency must be >= 1, got {concurrency}")
        self.form = get_form(form or default_form(model))
        self.url = chat_url(url) if self.form.endpoint == "chat" else completions_url(url)
        self.model = model
        self.scenario = scenario
        self.cache = JudgeCache(cache_path)
        self.concurrency = concurrency
        self.timeout_s = timeout_s
        self.max_retries = max_retries
        self.backoff_s = backoff_s
        self.batch_timeout_s = batch_timeout_s
        self.max_tokens = (4 if self.form.endpoint == "chat" else 1) if max_tokens is None \
            else max_tokens
        self.logprobs = logprobs
        self.prefill = prefill
        self.both_orders = both_orders
        self.on_tie = on_tie
        default_extra = ({"chat_template_kwargs": {"enable_thinking": False}}
                         if self.form.endpoint == "chat" else {})
        self.extra_body = default_extra if extra_body is None else dict(extra_body)
        self.down_cooldown_s = down_cooldown_s
        self.fallback = fallback or _rule_half
        self.totals: Dict[str, float] = {}
        self.last_stats: Dict[str, float] = {}
        # per pair of the last call: each order's answer (first, second, similar) [P, 2, 3]
        # (order 0 shows a first; nan where missing) for pairwise forms, the expected ratings
        # (a, b) [P, 2] for the rating form
        self.last_orders: Optional[np.ndarray] = None
        self.last_ratings: Optional[np.ndarray] = None
        self._down_until = 0.0
        self._down_lock = threading.Lock()
        self._pool: Optional[concurrent.futures.ThreadPoolExecutor] = None

    @classmethod
    def from_env(cls, env, url: Optional[str] = None, model: Optional[str] = None,
                 **kwargs) -> "LLMJudge":
        """A judge for a combat env; `url`/`model` default to `$LLM_URL`/`$LLM_MODEL`, else
        `DEFAULT_URL`/`DEFAULT_MODEL`."""
        return cls(url or os.environ.get("LLM_URL") or DEFAULT_URL,
                   model or os.environ.get("LLM_MODEL") or DEFAULT_MODEL,
                   ScenarioInfo.from_env(env), **kwargs)

    # -- one prompt -------------------------------------------------------------------------

    def cache_key(self, s1: Dict[str, object], s2: Optional[Dict[str, object]] = None) -> str:
        """Key of the answer to the prompt on `s1, s2` (`s2` None: one episode) for this model,
        prompt version and form (the `chat` form's key leaves the form out, as before forms)."""
        head = [self.model, PROMPT_VERSION] + ([] if self.form.name == "chat" else [self.form.name])
        blob = json.dumps(head + [self.scenario.name, s1, s2],
                          sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode("utf-8")).hexdigest()

    def request_body(self, prompt: str) -> dict:
        """The request for one prompt: chat-completions for the `chat` form, else a plain
        completion of the text (which ends right before the answer digit)."""
        if self.form.endpoint == "completion":
            body = {"model": self.model, "prompt": prompt, "max_tokens": self.max_tokens,
                    "temperature": 0.0}
            if self.logprobs:
                body["logprobs"] = 20
            body.update(self.extra_body)
            return body
        messages = [{"role": "user", "content": prompt}]
        body = {"model": self.model, "messages": messages, "max_tokens": self.max_tokens,
                "temperature": 0.0}
        if self.prefill:
            messages.append({"role": "assistant", "content": PREFILL})
            body.update(continue_final_message=True, add_generation_prompt=False)
        if self.logprobs:
            body.update(logprobs=True, top_logprobs=20)
        body.update(self.extra_body)
        return body

    def _server_down(self) -> bool:
        with self._down_lock:
            return time.monotonic() < self._down_until

    def _mark_down(self) -> None:
        with self._down_lock:
            self._down_until = time.monotonic() + self.down_cooldown_s

    def _ask(self, prompt: str) -> _Answer:
        """Send one prompt with retries; parse the reply (no cache here)."""
        counts: Dict[str, int] = {}
        start = time.monotonic()
        body = self.request_body(prompt)
        for attempt in range(self.max_retries + 1):
            if self._server_down():
                counts["server_down"] = counts.get("server_down", 0) + 1
                return _Answer(None, counts, time.monotonic() - start)
            if attempt:
                counts["retries"] = counts.get("retries", 0) + 1
                time.sleep(self.backoff_s * 2 ** (attempt - 1))
            counts["http_calls"] = counts.get("http_calls", 0) + 1
            try:
                reply = post_json(self.url, body, self.timeout_s)
            except JudgeRequestError as e:
                key = "error_" + e.kind
                counts[key] = counts.get(key, 0) + 1
                if e.kind not in RETRYABLE:
                    break
                if e.kind == "connection" and attempt == self.max_retries:
                    self._mark_down()
                continue
            probs = self._parse_reply(reply, counts)
            return _Answer(probs, counts, time.monotonic() - start)
        return _Answer(None, counts, time.monotonic() - start)

    def _parse_reply(self, reply: dict, counts: Dict[str, int]) -> Optional[np.ndarray]:
        completion = self.form.endpoint == "completion"
        try:
            choice = reply["choices"][0]
            content = (choice["text"] if completion else choice["message"].get("content")) or ""
        except (KeyError, IndexError, TypeError, AttributeError):
            counts["error_bad_reply"] = counts.get("error_bad_reply", 0) + 1
            return None
        timings = reply.get("timings") if isinstance(reply, dict) else None
        if isinstance(timings, dict):  # llama.cpp: prompt tokens processed / reused, times
            for name, key in (("server_prompt_tokens", "prompt_n"), ("server_cached_tokens",
                              "cache_n"), ("server_prompt_ms", "prompt_ms")):
                if isinstance(timings.get(key), (int, float)):
                    counts[name] = counts.get(name, 0) + timings[key]
        prefilled = self.prefill or completion  # a completion prompt ends before the digit
        answers = self.form.answers
        probs = parse_logprobs(choice, prefilled, answers) if self.logprobs else None
        if probs is not None:
            counts["logprob_answers"] = counts.get("logprob_answers", 0) + 1
            return probs
        if self.form.per_episode:
            digit = content.strip().lstrip(PREFILL)[:1]
            index = answers.index(digit) if digit and digit in answers else None
        else:
            text = content if (not prefilled or content.lstrip().startswith(PREFILL)) \
                else PREFILL + content
            index = parse_text(text)
        if index is None:
            counts["error_unparsed"] = counts.get("error_unparsed", 0) + 1
            return None
        counts["text_answers"] = counts.get("text_answers", 0) + 1
        return np.eye(len(answers))[index]

    def _ask_cached(self, key: str, prompt: str) -> _Answer:
        answer = self._ask(prompt)
        if answer.probs is not None:
            self.cache.put(key, answer.probs)
        return answer

    # -- a batch of pairs -------------------------------------------------------------------

    def _executor(self) -> concurrent.futures.ThreadPoolExecutor:
        if self._pool is None:
            self._pool = concurrent.futures.ThreadPoolExecutor(
                self.concurrency, thread_name_prefix="llm-judge")
        return self._pool

    def judge(
        self,
        features_a: np.ndarray,
        features_b: np.ndarray,
        returns_a: np.ndarray,
        returns_b: np.ndarray,
    ) -> Tuple[np.ndarray, np.ndarray, Dict[str, float]]:
        """Label pairs.

        Args:
          features_a, features_b: `[P, F]` terminal features of each pair's two episodes.
          returns_a, returns_b: `[P]` episodic returns (for the rule fallback).
        Returns:
          p `[P]` float32 probability that a is better, valid `[P]` bool, and stats: counts of
          pairs, llm_labels, fallbacks, ties, one_order, empty (a side with 0 steps: an
          unfilled buffer slot, never sent), prompts, cache_hits, http_calls,
          retries, error_* kinds, plus cache_hit_rate, latency_mean_s (per answered request)
          and wall_s.
        """
        start = time.monotonic()
        features_a, features_b = np.asarray(features_a), np.asarray(features_b)
        n_pairs = features_a.shape[0]
        rule_p, rule_valid = self.fallback(np.asarray(returns_a), np.asarray(returns_b))
        rule_p = np.asarray(rule_p, np.float32)
        p, valid = rule_p.copy(), np.asarray(rule_valid, bool).copy()

        summaries_a = [summarize(f, self.scenario) for f in features_a]
        summaries_b = [summarize(f, self.scenario) for f in features_b]
        per_episode = self.form.per_episode
        orders = ((0, 1), (1, 0)) if self.both_orders and not per_episode else ((0, 1),)
        stats: Dict[str, float] = {"pairs": n_pairs}

        def add(name, value=1):
            stats[name] = stats.get(name, 0) + value

        # unique prompts: key -> (first summary, second summary)
        wanted: Dict[str, Tuple[dict, dict]] = {}
        pair_keys: List[Optional[List[str]]] = []
        for sa, sb in zip(summaries_a, summaries_b):
            if sa["steps"] < 1 or sb["steps"] < 1:  # an empty buffer slot, not an episode
                pair_keys.append(None)
                continue
            keys = []
            if per_episode:  # one prompt per episode: keys of a, then b
                for s in (sa, sb):
                    key = self.cache_key(s)
                    keys.append(key)
                    wanted.setdefault(key, (s, None))
            else:
                for first, second in orders:
                    s1, s2 = (sa, sb)[first], (sa, sb)[second]
                    key = self.cache_key(s1, s2)
                    keys.append(key)
                    wanted.setdefault(key, (s1, s2))
            pair_keys.append(keys)

        answers: Dict[str, Optional[np.ndarray]] = {}
        futures = {}
        add("prompts", len(wanted))
        for key, (s1, s2) in wanted.items():
            cached = self.cache.get(key)
            if cached is not None:
                answers[key] = cached
                add("cache_hits")
            else:
                futures[self._executor().submit(
                    self._ask_cached, key, self.form.prompt(s1, s2, self.scenario))] = key
        latencies = []
        if futures:
            done, not_done = concurrent.futures.wait(futures, timeout=self.batch_timeout_s)
            for fut in not_done:
                fut.cancel()
                add("error_batch_timeout")
            for fut in done:
                answer = fut.result()
                answers[futures[fut]] = answer.probs
                for name, value in answer.counts.items():
                    add(name, value)
                if answer.probs is not None:
                    latencies.append(answer.latency_s)

        self.last_orders = np.full((n_pairs, 2, 3), np.nan)
        self.last_ratings = np.full((n_pairs, 2), np.nan)
        for i, keys in enumerate(pair_keys):
            if keys is None:
                add("empty")
                add("fallbacks")
                continue
            if per_episode:
                probs_a, probs_b = answers.get(keys[0]), answers.get(keys[1])
                if probs_a is None or probs_b is None:
                    add("fallbacks")
                    continue
                p_i, diff = rating_label(probs_a, probs_b)
                self.last_ratings[i] = (expected_rating(probs_a), expected_rating(probs_b))
                if self.on_tie == "rule" and abs(diff) < RATING_TIE:
                    add("ties")
                    add("fallbacks")
                    continue
                p[i] = p_i
                valid[i] = True
                add("llm_labels")
                continue
            got = []
            for (first, _), key in zip(orders, keys):
                probs = answers.get(key)
                if probs is None:
                    continue
                self.last_orders[i, first] = probs
                # (a better, b better, tie) from this order's (1st, 2nd, tie)
                got.append(probs if first == 0 else probs[[1, 0, 2]])
            if not got:
                add("fallbacks")
                continue
            if len(got) < len(orders):
                add("one_order")
            a_better, b_better, tie = np.mean(got, axis=0)
            if self.on_tie == "rule" and tie > max(a_better, b_better):
                add("ties")
                add("fallbacks")
                continue
            p[i] = a_better + 0.5 * tie
            valid[i] = True
            add("llm_labels")

        stats["cache_hit_rate"] = stats.get("cache_hits", 0) / max(len(wanted), 1)
        stats["latency_mean_s"] = float(np.mean(latencies)) if latencies else 0.0
        stats["wall_s"] = time.monotonic() - start
        for name, value in stats.items():
            if name not in PER_CALL_STATS:
                self.totals[name] = self.totals.get(name, 0) + value
        return p.astype(np.float32), valid, stats

    def __call__(self, features_a, features_b, returns_a, returns_b):
        """The trainer's host-judge signature: `-> (p [P], valid [P])`; stats of the call are
        kept in `last_stats`, running sums in `totals`."""
        p, valid, self.last_stats = self.judge(features_a, features_b, returns_a, returns_b)
        return p, valid

    def log_metrics(self) -> Dict[str, float]:
        """`judge/*` counters of the last call, for the training log (see `judge_metrics`)."""
        return judge_metrics(self.last_stats)

    def close(self) -> None:
        """Stop the worker threads (requests in flight finish in the background)."""
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None

    def __enter__(self) -> "LLMJudge":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


LOGGED_STATS = ("llm_labels", "fallbacks", "cache_hit_rate", "latency_mean_s", "wall_s",
                "retries", "ties")
PER_CALL_STATS = ("cache_hit_rate", "latency_mean_s")   # rates of one call: not added into `totals`
# the logged `judge/<name>` counts that add up over calls (host.label_totals sums them over a run)
SUMMED_STATS = tuple(k for k in LOGGED_STATS if k not in PER_CALL_STATS) + ("errors",)


def judge_metrics(stats: Dict[str, float], prefix: str = "judge/") -> Dict[str, float]:
    """The stats worth a training log line, as `judge/<name>` floats (0 where absent), plus
    `judge/fallback_rate` (fallbacks / pairs) and `judge/errors` (the sum of the `error_*`
    counts: failed requests, unreadable answers, prompts cut by the batch timeout)."""
    out = {prefix + k: float(stats.get(k, 0.0)) for k in LOGGED_STATS}
    out[prefix + "fallback_rate"] = float(stats.get("fallbacks", 0)) / max(stats.get("pairs", 0), 1)
    out[prefix + "errors"] = float(sum(v for k, v in stats.items() if k.startswith("error_")))
    return out


def judge_factory(env, settings: JudgeSettings, form: Optional[str] = None, on_tie: str = "rule") -> Judge:
    """The registry's factory for `JUDGE=llm`: an `LLMJudge` for a combat env from the settings'
    `llm_url`, `llm_model`, `llm_cache` (`off`: memory only), `llm_concurrency`, `llm_timeout_s`
    (filled when the Config was built, see `SETTINGS`); its fallback is the rule judge with `TIES`.
    The prompt form is the settings' `llm_form` (`LLM_FORM`; left out, it follows the model,
    `llm_forms.default_form`); `form` overrides it and `on_tie` is for tools such as
    experiments.judge_agreement (the registry passes neither)."""
    missing = [a for a in ("race", "num_allies", "num_enemies", "unit_type_names")
               if not hasattr(env, a)]
    if missing:
        raise ValueError(f"JUDGE=llm needs a combat env (ENV=protoss_5_vs_5, ...); "
                         f"{getattr(env, 'name', env)} has no {', '.join(missing)}")
    ties = settings.ties
    judge = LLMJudge.from_env(
        env, url=settings.llm_url, model=settings.llm_model,
        cache_path=None if settings.llm_cache == LLM_CACHE_OFF else settings.llm_cache,
        concurrency=settings.llm_concurrency, timeout_s=settings.llm_timeout_s, on_tie=on_tie,
        fallback=lambda ra, rb: rule_labels(ra, rb, ties), form=form or settings.llm_form)
    return Judge(judge, host=True)
