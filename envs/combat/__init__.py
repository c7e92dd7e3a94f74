"""SMACv2-style combat grid in pure JAX: nine scenarios, {protoss, terran, zerg} x
{5_vs_5, 10_vs_10, 10_vs_11}.

    import envs
    env = envs.make("protoss_5_vs_5", reward="sparse")   # or reward="dense" (SMAC's)
    state = env.reset(key); state = env.step(state, actions)   # actions [n] int32

See docs/combat.md and `envs.combat.env` for the observation, state and reward layouts.
"""
from __future__ import annotations

from typing import Dict

from envs.combat.env import CombatEnv
from envs.combat.scenarios import RACES, SIZES
from envs.core import unknown_name

NAMES = tuple(f"{race}_{size}" for race in RACES for size in SIZES)
ALIASES: Dict[str, str] = {}

__all__ = ["NAMES", "ALIASES", "CombatEnv", "make"]


def make(name: str, **overrides) -> CombatEnv:
    """Build scenario `name`; overrides: `reward` ('sparse' | 'dense'), `episode_length`,
    `p_reflect` (probability of the reflect start layout, SMACv2: 0.5)."""
    name = ALIASES.get(name, name)
    if name not in NAMES:
        raise unknown_name("combat scenario", name, NAMES)
    return CombatEnv(name, **overrides)
