"""SMACv2-style combat grid in pure JAX: nine scenarios, {protoss, terran, zerg} x
{5_vs_5, 10_vs_10, 10_vs_11}.

    import envs
    env = envs.make("protoss_5_vs_5", reward="sparse")   # or reward="dense" (SMAC's)
    state = env.reset(key); state = env.step(state, actions)   # actions [n] int32

See docs/combat.md and `envs.combat.env` for the observation, state and reward layouts.
"""
from __future__ import annotations

from typing import Dict

from envs.combat.env import REWARDS, CombatEnv
from envs.combat.scenarios import RACES, SIZES
from envs.core import Option, check_overrides, unknown_name

NAMES = tuple(f"{race}_{size}" for race in RACES for size in SIZES)
ALIASES: Dict[str, str] = {}

# the options of `make` (envs.core.Option), CombatEnv's keyword arguments
OPTIONS: Dict[str, Option] = {
    "reward": Option("choice", choices=REWARDS),
    "episode_length": Option("whole", low=1),
    "p_reflect": Option("number", low=0.0, high=1.0),
    "timeout_reward": Option("number", low=-1.0, high=0.0),
    "sequential_shots": Option("flag"),
}

__all__ = ["NAMES", "ALIASES", "OPTIONS", "CombatEnv", "check_options", "make"]


def check_options(name: str, **overrides) -> None:
    """Check every override against `OPTIONS` without building anything (envs.core.OptionError)."""
    check_overrides(name, overrides, OPTIONS)


def make(name: str, **overrides) -> CombatEnv:
    """Build scenario `name`; overrides: `reward` ('sparse' | 'dense'), `episode_length`,
    `p_reflect` (probability of the reflect start layout, SMACv2: 0.5)."""
    name = ALIASES.get(name, name)
    if name not in NAMES:
        raise unknown_name("combat scenario", name, NAMES)
    check_options(name, **overrides)
    return CombatEnv(name, **overrides)
