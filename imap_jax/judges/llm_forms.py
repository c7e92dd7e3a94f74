"""Prompt forms of the LLM judge: how a pair of episodes (or one episode) is put to the model and
how its answer becomes a label. Pure functions, numpy only; no network.

| form | endpoint | one prompt per | answer read from |
|---|---|---|---|
| `chat` | `/v1/chat/completions` | ordered pair (both orders asked) | digit after the pre-filled `#`: 1, 2, 0 |
| `completion` | `/v1/completions` | ordered pair | the same prompt as plain text ending in `Answer: #` |
| `fewshot` | `/v1/completions` | ordered pair | short pair summaries, four worked examples, then `Better: #` |
| `rating` | `/v1/completions` | episode | one episode's summary after six rated examples, `Score: #` and a digit 0-9 |

`chat` is the paper's Appendix B.2 prompt as a chat (the default for every model but Gemma 3
270M). `completion` is the same words with no chat turns: a base model never saw chat turns in
training. `fewshot` and `rating` show the model the pattern to continue (worked examples),
which is what a base model can do; both state each episode's outcome (victory, defeat, time-out)
in words, which the paper's prompt leaves to be inferred from the enemies' health. `rating`
asks once per episode (not per pair), so it has no order to bias and costs one prompt per
distinct episode; a pair's label compares the ratings' expected values:
`p = sigmoid((E[rating_a] - E[rating_b]) / RATING_TEMPERATURE)`.

    form = get_form(default_form("gemma3-270m"))      # -> FORMS["rating"]
    text = form.prompt(s1, s2, scenario)              # s2 is None for a per-episode form
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Dict, Optional, Sequence, Tuple

import numpy as np

from imap_jax.judges.llm_prompt import ANSWERS, ScenarioInfo, build_prompt

RATING_DIGITS = tuple(str(i) for i in range(10))  # the rating form's answers, 0 (worst) .. 9
RATING_TEMPERATURE = 1.0   # rating points per logit of p
RATING_TIE = 0.1           # |E[rating_a] - E[rating_b]| below this is a tie (on_tie="rule")
GEMMA_270M_DEFAULT = "rating"  # the measured best for the base Gemma 3 270M (experiments/results/judges_gemma)


@dataclass(frozen=True)
class PromptForm:
    """One way of asking.

    name: the form's name (part of the cache key unless `chat`).
    endpoint: `chat` (messages, assistant turn pre-filled with `#`) or `completion` (one text
      that ends right before the answer digit).
    per_episode: one prompt per episode (`prompt(s, None, scenario)`), else per ordered pair.
    answers: the digits read at the answer position, in the order of the soft answer.
    prompt: `(s1, s2 or None, scenario) -> text` (the user message for `chat`).
    """

    name: str
    endpoint: str
    per_episode: bool
    answers: Tuple[str, ...]
    prompt: Callable[[Dict[str, object], Optional[Dict[str, object]], ScenarioInfo], str]


# -- short episode summaries (the few-shot forms) ---------------------------------------------------

def outcome_word(s: Dict[str, object], n_allies: int) -> str:
    """`victory` (every enemy fighter dead, an ally alive), `defeat` (every ally dead), else
    `time-out`."""
    if s["won"]:
        return "victory"
    if s["ally_deaths"] >= n_allies:
        return "defeat"
    return "time-out"


def _percent(values: Sequence[float]) -> int:
    return int(round(100.0 * float(np.mean(values)))) if len(values) else 0


def episode_line(s: Dict[str, object], scenario: ScenarioInfo) -> str:
    """One line: outcome, allies alive and their mean health (and shields), enemies alive and
    their mean health, steps. E.g. `Outcome: victory. Allies alive 4 of 5, health 62%, shields
    40%. Enemies alive 0 of 5, health 0%, shields 0%. Steps 87.`"""
    shields = scenario.race == "protoss"
    ally = f"Allies alive {scenario.n_allies - s['ally_deaths']} of {scenario.n_allies}, " \
           f"health {_percent(s['ally_health'])}%"
    enemy = f"Enemies alive {scenario.n_enemies - s['enemy_deaths']} of {scenario.n_enemies}, " \
            f"health {_percent(s['enemy_health'])}%"
    if shields:
        ally += f", shields {_percent(s['ally_shield'])}%"
        enemy += f", shields {_percent(s['enemy_shield'])}%"
    return (f"Outcome: {outcome_word(s, scenario.n_allies)}. {ally}. {enemy}. "
            f"Steps {s['steps']}.")


def _example(n_allies: int, n_enemies: int, allies_alive: int, ally_health: float,
             enemies_alive: int, enemy_health: float, steps: int) -> Dict[str, object]:
    """A hand-made summary for a worked example (mean health spread evenly over the living)."""
    def side(n, alive, mean):
        per = min(1.0, mean * n / alive) if alive else 0.0
        return [per] * alive + [0.0] * (n - alive)

    ah, eh = side(n_allies, allies_alive, ally_health), side(n_enemies, enemies_alive, enemy_health)
    return {"ally_types": [], "enemy_types": [], "ally_health": ah, "enemy_health": eh,
            "ally_shield": [h * 0.5 for h in ah], "enemy_shield": [h * 0.5 for h in eh],
            "ally_deaths": n_allies - allies_alive, "enemy_deaths": n_enemies - enemies_alive,
            "steps": steps, "won": enemies_alive == 0 and allies_alive > 0}


def _rating_examples(scenario: ScenarioInfo):
    """(summary, rating) worked examples: the prompt's criteria (win, allies' health kept,
    enemies' health removed, shorter wins) on hand-made episodes, digits in mixed order."""
    n, m = scenario.n_allies, scenario.n_enemies
    return [
        (_example(n, m, 0, 0.0, m, 0.8, 60), 0),
        (_example(n, m, n, 0.9, 0, 0.0, 40), 9),
        (_example(n, m, 1, 0.1, 0, 0.0, 120), 6),
        (_example(n, m, 0, 0.0, max(1, m // 2), 0.3, 90), 2),
        (_example(n, m, max(1, n // 2), 0.4, 0, 0.0, 70), 8),
        (_example(n, m, max(1, n // 2), 0.3, max(1, m // 2), 0.4, 200), 4),
    ]


def _header(scenario: ScenarioInfo) -> str:
    return (f"StarCraft Multi-Agent Challenge, scenario {scenario.name}: {scenario.n_allies} "
            f"allied {scenario.race.capitalize()} units against {scenario.n_enemies} enemies. "
            "Victory means every enemy is defeated. A better episode keeps more allied health, "
            "removes more enemy health and wins sooner.\n")


def rating_prompt(s: Dict[str, object], s2: Optional[Dict[str, object]],
                  scenario: ScenarioInfo) -> str:
    """The per-episode rating prompt: header, rated examples, the episode, `Score: #`."""
    if s2 is not None:
        raise ValueError("the rating form rates one episode at a time")
    lines = [_header(scenario) + "Each episode is scored from 0 (worst) to 9 (best).\n"]
    for example, rating in _rating_examples(scenario):
        lines.append(f"Episode: {episode_line(example, scenario)}\nScore: #{rating}\n")
    lines.append(f"Episode: {episode_line(s, scenario)}\nScore: #")
    return "\n".join(lines)


def _pair_examples(scenario: ScenarioInfo):
    """(first, second, answer) worked examples, answers 1, 2, 2, 1 (no position pattern)."""
    ex = _rating_examples(scenario)
    return [(ex[1][0], ex[0][0], "1"), (ex[3][0], ex[4][0], "2"),
            (ex[5][0], ex[2][0], "2"), (ex[2][0], ex[3][0], "1")]


def fewshot_prompt(s1: Dict[str, object], s2: Optional[Dict[str, object]],
                   scenario: ScenarioInfo) -> str:
    """The pairwise few-shot prompt: header, four worked comparisons, the pair, `Better: #`."""
    lines = [_header(scenario) + "Which of two episodes is better? Answer #1 or #2 "
             "(#0 if they are equally good).\n"]
    for first, second, answer in _pair_examples(scenario):
        lines.append(f"Episode 1: {episode_line(first, scenario)}\n"
                     f"Episode 2: {episode_line(second, scenario)}\nBetter: #{answer}\n")
    lines.append(f"Episode 1: {episode_line(s1, scenario)}\n"
                 f"Episode 2: {episode_line(s2, scenario)}\nBetter: #")
    return "\n".join(lines)


def completion_prompt(s1: Dict[str, object], s2: Optional[Dict[str, object]],
                      scenario: ScenarioInfo) -> str:
    """The paper's prompt as one plain text ending in `Answer: #`."""
    return build_prompt(s1, s2, scenario) + "\n\nAnswer: #"


def chat_prompt(s1: Dict[str, object], s2: Optional[Dict[str, object]],
                scenario: ScenarioInfo) -> str:
    """The paper's prompt (the user message; the assistant turn is pre-filled with `#`)."""
    return build_prompt(s1, s2, scenario)


FORMS: Dict[str, PromptForm] = {
    "chat": PromptForm("chat", "chat", False, ANSWERS, chat_prompt),
    "completion": PromptForm("completion", "completion", False, ANSWERS, completion_prompt),
    "fewshot": PromptForm("fewshot", "completion", False, ANSWERS, fewshot_prompt),
    "rating": PromptForm("rating", "completion", True, RATING_DIGITS, rating_prompt),
}


def get_form(name: str) -> PromptForm:
    if name not in FORMS:
        raise ValueError(f"unknown prompt form {name!r}; choose from {', '.join(FORMS)}")
    return FORMS[name]


def is_gemma3_270m(model: str) -> bool:
    """Whether a model name is Gemma 3 270M (`gemma3-270m`, `google/gemma-3-270m`, a GGUF path)."""
    key = model.lower().replace("-", "").replace("_", "")
    return "gemma3270m" in key


def default_form(model: str) -> str:
    """The prompt form a model gets unless one is asked for: the measured best for the base
    Gemma 3 270M, the paper's chat prompt for every other model."""
    return GEMMA_270M_DEFAULT if is_gemma3_270m(model) else "chat"


# -- turning answers into labels ------------------------------------------------------------------

def expected_rating(probs: np.ndarray) -> float:
    """E[rating] of a soft answer `[10]` over RATING_DIGITS."""
    probs = np.asarray(probs, np.float64)
    return float(probs @ np.arange(len(probs)) / probs.sum())


def rating_label(probs_a: np.ndarray, probs_b: np.ndarray,
                 temperature: float = RATING_TEMPERATURE) -> Tuple[float, float]:
    """`(p, E_a - E_b)`: the probability that episode a is better from two ratings' soft answers,
    `sigmoid((E_a - E_b) / temperature)`, and the difference of expected ratings."""
    diff = expected_rating(probs_a) - expected_rating(probs_b)
    return 1.0 / (1.0 + math.exp(-diff / temperature)), diff


def position_bias(first_probs: np.ndarray) -> Dict[str, float]:
    """Position bias of pairwise answers `[N, 3]` (first, second, similar), one row per prompt
    (both orders of every pair): the mean of P(first) - P(second) (0: none; 1: always the first
    shown), and the share of prompts whose most likely answer is #1, #2, #0."""
    probs = np.asarray(first_probs, np.float64).reshape(-1, 3)
    probs = probs[np.all(np.isfinite(probs), axis=1)]
    if not len(probs):
        return {"first_minus_second": float("nan"), "argmax_first": float("nan"),
                "argmax_second": float("nan"), "argmax_similar": float("nan")}
    top = probs.argmax(axis=1)
    return {"first_minus_second": float(np.mean(probs[:, 0] - probs[:, 1])),
            "argmax_first": float(np.mean(top == 0)), "argmax_second": float(np.mean(top == 1)),
            "argmax_similar": float(np.mean(top == 2))}


def order_consistency(order_ab: np.ndarray, order_ba: np.ndarray) -> float:
    """Share of pairs `[P, 3]` x 2 whose preferred episode (a or b, most likely of the two)
    is the same when asked in either order (rows with a missing order skipped; 0.5 = chance)."""
    ab, ba = np.asarray(order_ab, np.float64), np.asarray(order_ba, np.float64)
    ok = np.all(np.isfinite(ab), axis=1) & np.all(np.isfinite(ba), axis=1)
    if not ok.any():
        return float("nan")
    pick_ab = ab[ok, 0] >= ab[ok, 1]          # a preferred when a is shown first
    pick_ba = ba[ok, 1] >= ba[ok, 0]          # a preferred when a is shown second
    return float(np.mean(pick_ab == pick_ba))
