"""Multi-agent MuJoCo on MJX: MaMuJoCo's split-joint tasks under one jit/vmap.

    from envs import mamujoco
    env = mamujoco.make("halfcheetah_2x3", physics="faithful", reward="sparse", agent_obsk=1)
    state = env.reset(jax.random.PRNGKey(0))
    state = env.step(state, jnp.zeros((env.num_agents, env.action_size)))

Names are `<robot>_<partition>`; overrides: `agent_obsk` (default 1), `reward` ('dense' or
'sparse'), `physics` ('auto' (default: native MuJoCo on CPU, MJX 'fast' on GPU/TPU), 'native',
or an MJX preset of `PHYSICS_PRESETS`), `episode_length`.
See docs/envs.md.
"""
from __future__ import annotations

from typing import Dict, Tuple

import envs as _registry
from envs.core import Option, check_overrides, unknown_name
from envs.mamujoco.env import (DEFAULT_PHYSICS, PHYSICS_CHOICES, PHYSICS_PRESETS, REWARD_MODES,  # noqa: F401
                               MaMuJoCoEnv, resolve_physics)
from envs.mamujoco.tasks import TASKS

NAMES: Tuple[str, ...] = tuple(
    f"{robot}_{partition}" for robot, task in TASKS.items() for partition in task.graph.partitions
)
# the short names are written once, in the registry (envs.ALIASES, which needs no heavy import)
ALIASES: Dict[str, str] = {alias: name for alias, name in _registry.ALIASES.items() if name in NAMES}
# the options of `make` (envs.core.Option); episode_length None = the task's own (-v5: 1000)
OPTIONS: Dict[str, Option] = {
    "agent_obsk": Option("whole", low=0),
    "reward": Option("choice", choices=REWARD_MODES),
    "physics": Option("choice", choices=PHYSICS_CHOICES),
    "episode_length": Option("whole", low=1, none=True),
}
OVERRIDES = tuple(OPTIONS)

__all__ = ["NAMES", "ALIASES", "PHYSICS_CHOICES", "PHYSICS_PRESETS", "DEFAULT_PHYSICS",
           "MaMuJoCoEnv", "OPTIONS", "check_options", "make"]


def check_options(name: str, **overrides) -> None:
    """Check every override's name and value against `OPTIONS` without building anything.

    Raises `envs.core.UnknownOptionError` (a TypeError) for an unknown override,
    `envs.core.OptionChoiceError` (an UnknownNameError) for an unknown physics backend or reward
    mode, `envs.core.OptionError` for any other bad value.
    """
    check_overrides(name, overrides, OPTIONS)


def make(name: str, **overrides) -> MaMuJoCoEnv:
    """Build task `name` (or an alias); raises `envs.core.UnknownNameError` for unknown names."""
    name = ALIASES.get(name, name)
    robot, _, partition = name.partition("_")   # robot names have no "_"; partitions may
    if robot not in TASKS:
        raise unknown_name("MaMuJoCo task", name, NAMES + tuple(ALIASES))
    check_options(name, **overrides)
    if partition not in TASKS[robot].graph.partitions:
        raise unknown_name(f"{robot} partition", partition, TASKS[robot].graph.partitions)
    return MaMuJoCoEnv(name, TASKS[robot], partition, **overrides)
