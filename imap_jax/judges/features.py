"""The `features` preference judge: the LLM prompt's criteria, scored in pure JAX inside the jit.

The paper's Appendix B.2 prompt asks a language model to prefer the trajectory that keeps allied
health, removes enemy health, loses fewer allies, kills more enemies and, in similar situations,
is shorter. This judge scores those terminal features of each episode with fixed, documented
weights and turns the score difference into a soft label:

    score(f) =  w_win          * won
              + w_ally_health  * mean(ally_health)          kept, in [0, 1]
              + w_ally_shield  * mean(ally_shield)          kept (0 for races without shields)
              + w_enemy_health * (1 - mean(enemy_health))   removed
              + w_enemy_shield * (1 - mean(enemy_shield))   removed
              - w_ally_deaths  * ally_deaths / n_allies
              + w_enemy_deaths * enemy_deaths / n_enemies
              + w_short_win    * won * (1 - steps / max_steps)

    p(a better than b) = sigmoid((score(a) - score(b)) / temperature)

Identical scores give exactly 0.5. `temperature=0` gives hard labels (1, 0 or 0.5).
The feature layout is `envs.combat.features` (shared with the combat env).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import jax
import jax.numpy as jnp

from envs.combat import features as combat_features
from imap_jax.judges.base import Judge, PairJudge

DEFAULT_MAX_STEPS = 200  # normaliser for `steps` when the env's episode length is not given
DEFAULT_TEMPERATURE = 0.1  # a score gap of 0.3 (e.g. 30% more ally health) gives p = 0.95


@dataclass(frozen=True)
class FeatureWeights:
    """Weights of the terminal-feature score (see the module docstring).

    The win bonus dominates: it exceeds the largest lead a lost episode can have on the other
    terms (a winner has removed all enemy health, up to surviving Medivacs, so only the ally
    terms can favour the loser: health 1 + shields 0.5 + deaths 0.5 = 2), so this judge agrees with the rule judge whenever
    the rule is decisive and breaks the rule's ties with the prompt's criteria. Health and
    shield fractions on each side come next; deaths add to the health terms (a dead unit already
    has health 0); a short win is a tie-breaker among wins.
    """

    win: float = 3.0
    ally_health: float = 1.0
    ally_shield: float = 0.5
    enemy_health: float = 1.0
    enemy_shield: float = 0.5
    ally_deaths: float = 0.5
    enemy_deaths: float = 0.5
    short_win: float = 0.25


def feature_score(
    features: jax.Array,
    n_allies: int,
    n_enemies: int,
    weights: FeatureWeights = FeatureWeights(),
    max_steps: int = DEFAULT_MAX_STEPS,
) -> jax.Array:
    """Score of episodes from their terminal features.

    Args:
      features: `[..., F]` combat episode features (`envs.combat.features` layout).
      n_allies, n_enemies: team sizes of the scenario.
      weights: term weights.
      max_steps: episode length limit, normalises `steps`.
    Returns:
      `[...]` float32 score; higher is better.
    """
    f = combat_features.unpack(jnp.asarray(features, jnp.float32), n_allies, n_enemies)
    won = f["won"]
    return (
        weights.win * won
        + weights.ally_health * f["ally_health"].mean(-1)
        + weights.ally_shield * f["ally_shield"].mean(-1)
        + weights.enemy_health * (1.0 - f["enemy_health"].mean(-1))
        + weights.enemy_shield * (1.0 - f["enemy_shield"].mean(-1))
        - weights.ally_deaths * f["ally_deaths"] / n_allies
        + weights.enemy_deaths * f["enemy_deaths"] / n_enemies
        + weights.short_win * won * (1.0 - jnp.clip(f["steps"] / max_steps, 0.0, 1.0))
    )


def score_to_label(score_a: jax.Array, score_b: jax.Array, temperature: float) -> jax.Array:
    """`p(a better)` from two scores: sigmoid of the difference, or hard when temperature is 0."""
    diff = score_a - score_b
    if temperature == 0:
        return 0.5 * (1.0 + jnp.sign(diff))
    return jax.nn.sigmoid(diff / temperature)


def make_feature_judge(
    n_allies: int,
    n_enemies: int,
    max_steps: int = DEFAULT_MAX_STEPS,
    temperature: float = DEFAULT_TEMPERATURE,
    **weights: float,
) -> PairJudge:
    """Build the in-jit `features` judge for one scenario.

    Args:
      n_allies, n_enemies: team sizes (fix the feature layout).
      max_steps: the env's episode length limit.
      temperature: softness of the label; 0 gives hard labels.
      **weights: overrides of `FeatureWeights` fields, e.g. `win=2.0`.
    Returns:
      `judge(features_a [F], features_b [F], return_a [], return_b []) -> (p_a_better [],
      valid [])`, pure and vmappable; returns are ignored, every pair is valid.
    """
    if temperature < 0:
        raise ValueError(f"temperature must be >= 0, got {temperature}")
    unknown = set(weights) - set(asdict(FeatureWeights()))
    if unknown:
        raise ValueError(
            f"unknown feature weights {sorted(unknown)}; valid: {sorted(asdict(FeatureWeights()))}"
        )
    w = FeatureWeights(**weights)

    def judge(features_a, features_b, return_a, return_b):
        del return_a, return_b
        score_a = feature_score(features_a, n_allies, n_enemies, w, max_steps)
        score_b = feature_score(features_b, n_allies, n_enemies, w, max_steps)
        p = score_to_label(score_a, score_b, temperature)
        return p, jnp.ones(p.shape, bool)

    return judge


def feature_judge_for_env(env, **kwargs) -> PairJudge:
    """`make_feature_judge` sized from a combat env (`num_allies`, `num_enemies`,
    `episode_length`); `kwargs` as in `make_feature_judge`."""
    kwargs.setdefault("max_steps", env.episode_length)
    return make_feature_judge(env.num_allies, env.num_enemies, **kwargs)


def judge_factory(env, settings) -> Judge:
    """The registry's factory for `JUDGE=features` (a combat env; in-jit judge; no settings read)."""
    del settings
    if not hasattr(env, "num_allies"):
        raise ValueError(f"JUDGE=features needs a combat env (ENV=protoss_5_vs_5, ...); "
                         f"{getattr(env, 'name', env)} has no unit features")
    return Judge(feature_judge_for_env(env), host=False)
