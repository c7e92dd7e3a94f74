"""The `llm` preference judge: the paper's Appendix B.2 prompt sent to a local chat server.

Host side, between compiled training chunks: numpy in, numpy out.

    judge = LLMJudge.from_env(env)                   # LLM_URL, LLM_MODEL from the environment
    p, valid, stats = judge.judge(feat_a, feat_b, ret_a, ret_b)    # [P, F], [P, F], [P], [P]

For each pair it builds the prompt (scenario, both teams' unit configurations, each trajectory's
final state and length) in both orders, POSTs them to an OpenAI-compatible
`/v1/chat/completions` (vLLM, llama.cpp `llama-server`, Ollama, SGLang), and reads the answer:

- the assistant turn is pre-filled with `#`, so the first generated token is the digit; when the
  server returns `top_logprobs`, the probabilities of `1`, `2` and `0` give a soft answer;
- otherwise the text is parsed for `#1` / `#2` / `#0` (one distinct digit, else nonsense).

The two orders are averaged (cancelling position bias) into (a better, b better, tie) and
`p = a + tie / 2`. When the tie dominates and `on_tie="rule"` (the paper's choice), or when the
server is down, slow, or answers nonsense for both orders, the pair gets the rule label
(returns compared) and is counted in `stats`. Training never stops because of the judge.

Answers are cached on disk (JSON lines), keyed by model, prompt version, scenario and the two
trajectory summaries, so a pair seen again costs nothing. Requests run concurrently on a bounded
thread pool, each with a timeout and retries with exponential backoff; after a refused
connection the server is considered down for `down_cooldown_s` and requests fail fast.
Only the standard library is used for HTTP.
"""
from __future__ import annotations

import concurrent.futures
import hashlib
import importlib.util
import http.client
import json
import math
import os
import re
import socket
import threading
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from envs.combat import features as combat_features

PROMPT_VERSION = "b2-v1"  # bump when the prompt text changes: it is part of the cache key
DEFAULT_URL = "http://127.0.0.1:8080"
DEFAULT_MODEL = "Qwen/Qwen3-4B"
ANSWERS = ("1", "2", "0")  # first trajectory better, second better, similar
PREFILL = "#"
_ANSWER_RE = re.compile(r"#\s*([012])(?![0-9])")

# Unit descriptions for the configuration lines: (plural, what it is).
UNIT_INFO: Dict[str, Tuple[str, str]] = {
    "stalker": ("Stalkers", "ranged Protoss units with shields"),
    "zealot": ("Zealots", "melee Protoss units with shields"),
    "colossus": ("Colossi", "long-range Protoss units with splash damage and shields"),
    "marine": ("Marines", "ranged Terran infantry"),
    "marauder": ("Marauders", "ranged, armoured Terran infantry"),
    "medivac": ("Medivacs", "Terran air units that heal allies and cannot attack"),
    "zergling": ("Zerglings", "fast melee Zerg units"),
    "hydralisk": ("Hydralisks", "ranged Zerg units"),
    "baneling": ("Banelings", "Zerg units that explode on contact, damaging an area"),
}
_NUMBER_WORDS = (
    "zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine", "ten",
    "eleven", "twelve",
)
RACES_WITH_SHIELDS = ("protoss",)


# ----------------------------------------------------------------------------------------------
# Prompt


@dataclass(frozen=True)
class ScenarioInfo:
    """What the prompt says about the scenario."""

    name: str
    race: str
    n_allies: int
    n_enemies: int
    unit_type_names: Tuple[str, ...]

    @classmethod
    def from_env(cls, env) -> "ScenarioInfo":
        """From a combat env (`name`, `race`, `num_allies`, `num_enemies`, `unit_type_names`)."""
        return cls(env.name, env.race, env.num_allies, env.num_enemies,
                   tuple(env.unit_type_names))

    @classmethod
    def from_name(cls, name: str) -> "ScenarioInfo":
        """From a combat scenario name such as `protoss_5_vs_5` (no env needed)."""
        race, n_allies, _, n_enemies = name.split("_")
        return cls(name, race, int(n_allies), int(n_enemies), combat_features.RACE_UNITS[race])


def summarize(features: np.ndarray, scenario: ScenarioInfo) -> Dict[str, object]:
    """Rounded, JSON-able summary of one episode's terminal features `[F]` (what the prompt shows
    and what the cache key hashes). Non-finite entries read as 0, type indices are clipped."""
    clean = np.nan_to_num(np.asarray(features, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    f = combat_features.unpack(clean, scenario.n_allies, scenario.n_enemies)
    last_type = len(scenario.unit_type_names) - 1

    def types(values):
        return [scenario.unit_type_names[int(np.clip(round(v), 0, last_type))] for v in values]

    def fractions(values):
        return [round(float(v), 3) for v in values]

    return {
        "ally_types": types(f["ally_type"]),
        "enemy_types": types(f["enemy_type"]),
        "ally_health": fractions(f["ally_health"]),
        "enemy_health": fractions(f["enemy_health"]),
        "ally_shield": fractions(f["ally_shield"]),
        "enemy_shield": fractions(f["enemy_shield"]),
        "ally_deaths": int(round(float(f["ally_deaths"]))),
        "enemy_deaths": int(round(float(f["enemy_deaths"]))),
        "steps": int(round(float(f["steps"]))),
        "won": bool(f["won"] > 0.5),
    }


def _count_word(n: int) -> str:
    return _NUMBER_WORDS[n] if n < len(_NUMBER_WORDS) else str(n)


def configuration_text(unit_types: Sequence[str], type_order: Sequence[str]) -> str:
    """E.g. `two Stalkers and three Zealots`, types listed in `type_order`."""
    parts = []
    for t in type_order:
        n = sum(1 for u in unit_types if u == t)
        if n:
            noun = t.capitalize() if n == 1 else UNIT_INFO.get(t, (t + "s", ""))[0]
            parts.append(f"{_count_word(n)} {noun}")
    return parts[0] if len(parts) == 1 else ", ".join(parts[:-1]) + " and " + parts[-1]


def unit_notes(type_order: Sequence[str]) -> str:
    """E.g. `Stalkers are ranged Protoss units with shields; Zealots are ...`."""
    return "; ".join(f"{UNIT_INFO[t][0]} are {UNIT_INFO[t][1]}" for t in type_order
                     if t in UNIT_INFO)


def _numbers(values: Sequence[float]) -> str:
    return ", ".join(f"{v:.3f}" for v in values)


def _trajectory_block(index: int, s: Dict[str, object], show_config: bool, shields: bool,
                      type_order: Sequence[str]) -> str:
    lines = [f"[Trajectory {index}]"]
    if show_config:
        lines.append("0. Allied Team Agent Configuration : "
                     + configuration_text(s["ally_types"], type_order))
        lines.append("   Enemy Team Agent Configuration : "
                     + configuration_text(s["enemy_types"], type_order))
    items = [("Allied Agents Health", _numbers(s["ally_health"])),
             ("Enemy Agents Health", _numbers(s["enemy_health"]))]
    if shields:
        items += [("Allied Agents Shields", _numbers(s["ally_shield"])),
                  ("Enemy Agents Shields", _numbers(s["enemy_shield"]))]
    items += [("Number of Allied Deaths", str(s["ally_deaths"])),
              ("Number of Enemy Deaths", str(s["enemy_deaths"])),
              ("Total Remaining Health of Allies", f"{sum(s['ally_health']):.3f}"),
              ("Total Remaining Health of Enemies", f"{sum(s['enemy_health']):.3f}")]
    if shields:
        items += [("Total Remaining Shields of Allies", f"{sum(s['ally_shield']):.3f}"),
                  ("Total Remaining Shields of Enemies", f"{sum(s['enemy_shield']):.3f}")]
    lines.append("1. Final State Information")
    lines += [f"    {k}) {name} : {value}" for k, (name, value) in enumerate(items, 1)]
    lines.append(f"2. Total Number of Steps : {s['steps']}")
    return "\n".join(lines)


def build_prompt(s1: Dict[str, object], s2: Dict[str, object], scenario: ScenarioInfo) -> str:
    """The Appendix B.2 prompt comparing trajectory summaries `s1` and `s2`.

    When both episodes drew the same unit mix it is stated once, as in the paper; otherwise each
    trajectory states its own.
    """
    same = s1["ally_types"] == s2["ally_types"] and s1["enemy_types"] == s2["enemy_types"]
    shields = scenario.race in RACES_WITH_SHIELDS
    order = scenario.unit_type_names
    if same:
        allies = configuration_text(s1["ally_types"], order)
        enemies = configuration_text(s1["enemy_types"], order)
    else:
        allies = enemies = "drawn anew for each trajectory, given with each trajectory below"
    health_note = "health and shields are" if shields else "health is"
    return f"""You are a helpful and honest judge of good game playing and progress in the StarCraft Multi-Agent Challenge game. Always answer as helpfully as possible, while being truthful.
If you don't know the answer to a question, please don't share false information.
I'm looking to have you evaluate a scenario in the StarCraft Multi-Agent Challenge. Your role will be to assess how much the actions taken by multiple agents in a given situation have contributed to achieving victory.

The basic information for the evaluation is as follows.

- Scenario : {scenario.name} ({scenario.n_allies} {scenario.race.capitalize()} allies against {scenario.n_enemies} enemies)
- Allied Team Agent Configuration : {allies}.
- Enemy Team Agent Configuration : {enemies}.
- Unit Types : {unit_notes(order)}.
- Situation Description : The situation involves the allied team and the enemy team engaging in combat, where victory is achieved by defeating all the enemies.
- Objective : Defeat all enemy agents while ensuring as many allied agents as possible survive.
* Important Notice : You should prefer the trajectory where our allies' health is preserved while significantly reducing the enemy's health. In similar situations, you should prefer shorter trajectory lengths.

I will provide you with two trajectories, and you should select the better trajectory based on the outcomes of these trajectories. Regarding the trajectory, it will inform you about the final states, and you should select the better case based on these two trajectories. Remaining {health_note} given as fractions of the maximum, per agent.

{_trajectory_block(1, s1, not same, shields, order)}

{_trajectory_block(2, s2, not same, shields, order)}

Your task is to inform which one is better between [Trajectory1] and [Trajectory2] based on the information mentioned above. For example, if [Trajectory 1] seems better, output #1, and if [Trajectory 2] seems better, output #2. If it's difficult to judge or they seem similar, please output #0.
* Important : Generally, it is considered better when fewer allied agents are killed or injured while inflicting more damage on the enemy.

Omit detailed explanations and just provide the answer."""


# ----------------------------------------------------------------------------------------------
# Parsing


def parse_text(text: str) -> Optional[int]:
    """Index into ANSWERS of the one distinct `#1`/`#2`/`#0` in `text`, or None (no answer, or
    conflicting answers)."""
    found = {m.group(1) for m in _ANSWER_RE.finditer(text)}
    if len(found) != 1:
        return None
    return ANSWERS.index(found.pop())


def _answer_token(token: str) -> Optional[str]:
    t = token.strip().lstrip(PREFILL).strip()
    return t if t in ANSWERS else None


def parse_logprobs(choice: dict, prefilled: bool) -> Optional[np.ndarray]:
    """Soft answer `[3]` (probabilities of ANSWERS, summing to 1) from a chat choice's logprobs.

    Uses the position of the answer digit, which must open the reply: the first token (after a
    `#` pre-fill, or a token like `#1`), or the second after a leading `#`. Returns None when the
    server sent no logprobs or the reply does not start with an answer.
    """
    entries = ((choice.get("logprobs") or {}).get("content")) or []
    position = None
    for i, entry in enumerate(entries[:2]):
        token = entry.get("token", "")
        opens = prefilled if i == 0 else entries[0].get("token", "").strip() == PREFILL
        if _answer_token(token) is not None and (opens or token.strip().startswith(PREFILL)):
            position = i
            break
    if position is None:
        return None
    mass = np.zeros(len(ANSWERS))
    for alt in entries[position].get("top_logprobs") or []:
        digit = _answer_token(alt.get("token", ""))
        logprob = alt.get("logprob")
        if digit is not None and isinstance(logprob, (int, float)) and math.isfinite(logprob):
            mass[ANSWERS.index(digit)] += math.exp(logprob)
    if mass.sum() <= 0:
        return None
    return mass / mass.sum()


def rule_labels(returns_a: np.ndarray, returns_b: np.ndarray,
                ties: str = "half") -> Tuple[np.ndarray, np.ndarray]:
    """The rule judge on the host (as `preferences.rule_label`): `p = 1, 0, 0.5` for a higher,
    lower, equal return; equal returns are invalid with `ties="drop"`, valid with `"half"`."""
    ra, rb = np.asarray(returns_a, np.float64), np.asarray(returns_b, np.float64)
    p = 0.5 * (1.0 + np.sign(ra - rb))
    valid = ra != rb if ties == "drop" else np.ones(p.shape, bool)
    return p.astype(np.float32), valid


# ----------------------------------------------------------------------------------------------
# Cache


class JudgeCache:
    """Answers by key, kept in memory and appended to a JSON-lines file (None: memory only).
    Thread-safe. A corrupt line (e.g. a run killed mid-write) is skipped on load."""

    def __init__(self, path: Optional[str] = None):
        self.path = path
        self._lock = threading.Lock()
        self._data: Dict[str, List[float]] = {}
        if path and os.path.exists(path):
            with open(path, encoding="utf-8") as fh:
                for line in fh:
                    try:
                        row = json.loads(line)
                        self._data[row["key"]] = [float(x) for x in row["answer"]]
                    except (ValueError, KeyError, TypeError):
                        continue

    def __len__(self) -> int:
        return len(self._data)

    def get(self, key: str) -> Optional[np.ndarray]:
        with self._lock:
            value = self._data.get(key)
        return None if value is None else np.asarray(value)

    def put(self, key: str, answer: np.ndarray) -> None:
        row = [float(x) for x in answer]
        with self._lock:
            self._data[key] = row
            if self.path:
                os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
                with open(self.path, "a", encoding="utf-8") as fh:
                    fh.write(json.dumps({"key": key, "answer": row}) + "\n")


# ----------------------------------------------------------------------------------------------
# HTTP


class JudgeRequestError(Exception):
    """A failed chat request; `kind` is the stats counter it lands in."""

    def __init__(self, kind: str, detail: str = ""):
        super().__init__(f"{kind}: {detail}")
        self.kind = kind


RETRYABLE = ("connection", "timeout", "disconnect", "http_5xx", "http_429", "bad_json")


def chat_url(url: str) -> str:
    """The chat-completions endpoint for a base URL (`http://host:port`, `.../v1`, or the full
    endpoint)."""
    url = url.rstrip("/")
    if url.endswith("/chat/completions"):
        return url
    if url.endswith("/v1"):
        return url + "/chat/completions"
    return url + "/v1/chat/completions"


def post_json(url: str, body: dict, timeout_s: float) -> dict:
    """POST `body` as JSON, return the decoded reply; raise JudgeRequestError by failure kind."""
    request = urllib.request.Request(
        url, data=json.dumps(body).encode("utf-8"),
        headers={"Content-Type": "application/json"}, method="POST")
    try:
        with urllib.request.urlopen(request, timeout=timeout_s) as reply:
            raw = reply.read()
    except urllib.error.HTTPError as e:
        kind = "http_429" if e.code == 429 else ("http_5xx" if e.code >= 500 else "http_4xx")
        raise JudgeRequestError(kind, f"HTTP {e.code}") from None
    except (http.client.IncompleteRead, http.client.RemoteDisconnected,
            ConnectionResetError, BrokenPipeError) as e:
        raise JudgeRequestError("disconnect", repr(e)) from None
    except (socket.timeout, TimeoutError) as e:
        raise JudgeRequestError("timeout", repr(e)) from None
    except urllib.error.URLError as e:
        if isinstance(e.reason, (socket.timeout, TimeoutError)):
            raise JudgeRequestError("timeout", repr(e.reason)) from None
        raise JudgeRequestError("connection", repr(e.reason)) from None
    except (http.client.HTTPException, OSError) as e:
        raise JudgeRequestError("connection", repr(e)) from None
    try:
        return json.loads(raw)
    except ValueError:
        raise JudgeRequestError("bad_json", raw[:80].decode("utf-8", "replace")) from None


# ----------------------------------------------------------------------------------------------
# The judge


@dataclass
class _Answer:
    """Outcome of one prompt (one order of one pair)."""

    probs: Optional[np.ndarray]  # [3] over ANSWERS, None when failed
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
        servers finish `#1`.
      logprobs: ask for `top_logprobs` to get soft answers.
      prefill: pre-fill the assistant turn with `#` (llama-server does this by default; vLLM via
        `continue_final_message`, sent too).
      both_orders: ask (a, b) and (b, a) and average, cancelling position bias.
      on_tie: `"rule"` (the paper: a `#0` answer keeps the rule label) or `"half"` (label 0.5).
      extra_body: merged into each request; the default turns Qwen3's thinking off.
      down_cooldown_s: after a refused connection, fail fast for this long.
      fallback: `(returns_a [P], returns_b [P]) -> (p [P], valid [P])`, default `rule_labels`.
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
        max_tokens: int = 4,
        logprobs: bool = True,
        prefill: bool = True,
        both_orders: bool = True,
        on_tie: str = "rule",
        extra_body: Optional[dict] = None,
        down_cooldown_s: float = 30.0,
        fallback: Optional[Callable[[np.ndarray, np.ndarray],
                                    Tuple[np.ndarray, np.ndarray]]] = None,
    ):
        if on_tie not in ("rule", "half"):
            raise ValueError(f"on_tie must be 'rule' or 'half', got {on_tie!r}")
        if concurrency < 1:
            raise ValueError(f"concurrency must be >= 1, got {concurrency}")
        self.url = chat_url(url)
        self.model = model
        self.scenario = scenario
        self.cache = JudgeCache(cache_path)
        self.concurrency = concurrency
        self.timeout_s = timeout_s
        self.max_retries = max_retries
        self.backoff_s = backoff_s
        self.batch_timeout_s = batch_timeout_s
        self.max_tokens = max_tokens
        self.logprobs = logprobs
        self.prefill = prefill
        self.both_orders = both_orders
        self.on_tie = on_tie
        self.extra_body = ({"chat_template_kwargs": {"enable_thinking": False}}
                           if extra_body is None else dict(extra_body))
        self.down_cooldown_s = down_cooldown_s
        self.fallback = fallback or rule_labels
        self.totals: Dict[str, float] = {}
        self.last_stats: Dict[str, float] = {}
        self._down_until = 0.0
        self._down_lock = threading.Lock()
        self._pool: Optional[concurrent.futures.ThreadPoolExecutor] = None

    @classmethod
    def from_env(cls, env, url: Optional[str] = None, model: Optional[str] = None,
                 **kwargs) -> "LLMJudge":
        """A judge for a combat env; `url`/`model` default to `$LLM_URL`/`$LLM_MODEL`."""
        return cls(url or os.environ.get("LLM_URL", DEFAULT_URL),
                   model or os.environ.get("LLM_MODEL", DEFAULT_MODEL),
                   ScenarioInfo.from_env(env), **kwargs)

    # -- one prompt -------------------------------------------------------------------------

    def cache_key(self, s1: Dict[str, object], s2: Dict[str, object]) -> str:
        """Key of the answer to `build_prompt(s1, s2)` for this model and prompt version."""
        blob = json.dumps([self.model, PROMPT_VERSION, self.scenario.name, s1, s2],
                          sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode("utf-8")).hexdigest()

    def request_body(self, prompt: str) -> dict:
        """The chat-completions request for one prompt."""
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
        try:
            choice = reply["choices"][0]
            content = choice["message"].get("content") or ""
        except (KeyError, IndexError, TypeError, AttributeError):
            counts["error_bad_reply"] = counts.get("error_bad_reply", 0) + 1
            return None
        probs = parse_logprobs(choice, self.prefill) if self.logprobs else None
        if probs is not None:
            counts["logprob_answers"] = counts.get("logprob_answers", 0) + 1
            return probs
        text = content if (not self.prefill or content.lstrip().startswith(PREFILL)) \
            else PREFILL + content
        index = parse_text(text)
        if index is None:
            counts["error_unparsed"] = counts.get("error_unparsed", 0) + 1
            return None
        counts["text_answers"] = counts.get("text_answers", 0) + 1
        return np.eye(len(ANSWERS))[index]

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
        orders = ((0, 1), (1, 0)) if self.both_orders else ((0, 1),)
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
                    self._ask_cached, key, build_prompt(s1, s2, self.scenario))] = key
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

        for i, keys in enumerate(pair_keys):
            if keys is None:
                add("empty")
                add("fallbacks")
                continue
            got = []
            for (first, _), key in zip(orders, keys):
                probs = answers.get(key)
                if probs is None:
                    continue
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
            if name not in ("cache_hit_rate", "latency_mean_s"):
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


def judge_metrics(stats: Dict[str, float], prefix: str = "judge/") -> Dict[str, float]:
    """The stats worth a training log line, as `judge/<name>` floats (0 where absent), plus
    `judge/fallback_rate` (fallbacks / pairs)."""
    out = {prefix + k: float(stats.get(k, 0.0)) for k in LOGGED_STATS}
    out[prefix + "fallback_rate"] = float(stats.get("fallbacks", 0)) / max(stats.get("pairs", 0), 1)
    return out


# ----------------------------------------------------------------------------------------------
# Registration as JUDGE=llm

CACHE_FILE = "llm_judge_cache.jsonl"


def judge_factory(env, config) -> "object":
    """`preferences` factory for `JUDGE=llm`: an `LLMJudge` for a combat env, configured from
    `$LLM_URL`, `$LLM_MODEL`, `$LLM_CACHE` (default `<OUT_DIR>/llm_judge_cache.jsonl`),
    `$LLM_CONCURRENCY` and `$LLM_TIMEOUT_S`; its fallback is the rule judge with `TIES`."""
    from imap_jax import preferences

    missing = [a for a in ("race", "num_allies", "num_enemies", "unit_type_names")
               if not hasattr(env, a)]
    if missing:
        raise ValueError(f"JUDGE=llm needs a combat env (ENV=protoss_5_vs_5, ...); "
                         f"{getattr(env, 'name', env)} has no {', '.join(missing)}")
    ties = getattr(config, "ties", "half")
    cache = os.environ.get("LLM_CACHE") or os.path.join(getattr(config, "out_dir", "."),
                                                        CACHE_FILE)
    judge = LLMJudge.from_env(
        env, cache_path=cache,
        concurrency=int(os.environ.get("LLM_CONCURRENCY", "8")),
        timeout_s=float(os.environ.get("LLM_TIMEOUT_S", "30")),
        on_tie="rule",
        fallback=lambda ra, rb: rule_labels(ra, rb, ties))
    return preferences.Judge(judge, host=True)


def _register() -> None:
    if importlib.util.find_spec("imap_jax.preferences") is None:
        return  # used without the trainer
    from imap_jax import preferences

    preferences.register_judge("llm", judge_factory)


_register()
