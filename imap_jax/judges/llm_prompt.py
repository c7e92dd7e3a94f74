"""The LLM judge's words: trajectory summaries, the paper's Appendix B.2 prompt, and reading
the answer (text or logprobs). Pure functions, numpy only; no network.

    s1, s2 = summarize(features_a, scenario), summarize(features_b, scenario)   # [F] -> dict
    prompt = build_prompt(s1, s2, scenario)
    index = parse_text("#2")                      # -> 1, an index into ANSWERS
    probs = parse_logprobs(choice, prefilled=True)   # -> [3] over ANSWERS, or None

The summaries are also what the answer cache hashes (`imap_jax.judges.llm.LLMJudge.cache_key`);
bump `PROMPT_VERSION` when the text changes.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

from envs.combat import features as combat_features

PROMPT_VERSION = "b2-v1"  # bump when the prompt text changes: it is part of the cache key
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




def parse_text(text: str) -> Optional[int]:
    """Index into ANSWERS of the one distinct `#1`/`#2`/`#0` in `text`, or None (no answer, or
    conflicting answers)."""
    found = {m.group(1) for m in _ANSWER_RE.finditer(text)}
    if len(found) != 1:
        return None
    return ANSWERS.index(found.pop())


def _answer_token(token: str, answers: Sequence[str] = ANSWERS) -> Optional[str]:
    t = token.strip().lstrip(PREFILL).strip()
    return t if t in answers else None


def parse_logprobs(choice: dict, prefilled: bool,
                   answers: Sequence[str] = ANSWERS) -> Optional[np.ndarray]:
    """Soft answer `[len(answers)]` (probabilities of `answers`, default ANSWERS, summing to 1)
    from a chat or completion choice's logprobs (llama.cpp and vLLM send both in the chat
    layout, `logprobs.content[i].top_logprobs`).

    Uses the position of the answer digit, which must open the reply: the first token (after a
    `#` pre-fill, or a token like `#1`), or the second after a leading `#`. Returns None when the
    server sent no logprobs or the reply does not start with an answer.
    """
    entries = ((choice.get("logprobs") or {}).get("content")) or []
    position = None
    for i, entry in enumerate(entries[:2]):
        token = entry.get("token", "")
        opens = prefilled if i == 0 else entries[0].get("token", "").strip() == PREFILL
        if (_answer_token(token, answers) is not None
                and (opens or token.strip().startswith(PREFILL))):
            position = i
            break
    if position is None:
        return None
    mass = np.zeros(len(answers))
    for alt in entries[position].get("top_logprobs") or []:
        digit = _answer_token(alt.get("token", ""), answers)
        logprob = alt.get("logprob")
        if digit is not None and isinstance(logprob, (int, float)) and math.isfinite(logprob):
            mass[list(answers).index(digit)] += math.exp(logprob)
    if mass.sum() <= 0:
        return None
    return mass / mass.sum()
