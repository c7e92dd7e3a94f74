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

from envs.core import unknown_name
from envs.mamujoco.env import (DEFAULT_PHYSICS, PHYSICS_CHOICES, PHYSICS_PRESETS, REWARD_MODES,
                               MaMuJoCoEnv, resolve_physics)
from envs.mamujoco.tasks import TASKS

NAMES: Tuple[str, ...] = tuple(
    f"{robot}_{partition}" for robot, task in TASKS.items() for partition in task.graph.partitions
)
ALIASES: Dict[str, str] = {
    "halfcheetah": "halfcheetah_2x3",
    "hopper": "hopper_3x1",
    "swimmer": "swimmer_2x1",
    "reacher": "reacher_2x1",
}
OVERRIDES = ("agent_obsk", "reward", "physics", "episode_length")

__all__ = ["NAMES", "ALIASES", "PHYSICS_CHOICES", "PHYSICS_PRESETS", "DEFAULT_PHYSICS",
           "MaMuJoCoEnv", "check_options", "make"]


def check_options(name: str, **overrides) -> None:
    """Check override names and the cheap-to-check values without building anything.

    Raises TypeError for an unknown override, `envs.core.UnknownNameError` for an unknown
    physics backend or reward mode.
    """
    unknown = set(overrides) - set(OVERRIDES)
    if unknown:
        raise TypeError(f"unknown override(s) {sorted(unknown)}; valid: {', '.join(OVERRIDES)}")
    if "physics" in overrides:
        resolve_physics(overrides["physics"])
    if "reward" in overrides and overrides["reward"] not in REWARD_MODES:
        raise unknown_name("reward mode", overrides["reward"], REWARD_MODES)


def make(name: str, **overrides) -> MaMuJoCoEnv:
    """Build task `name` (or an alias); raises `envs.core.UnknownNameError` for unknown names."""
    name = ALIASES.get(name, name)
    robot, _, partition = name.rpartition("_")
    if robot not in TASKS:
        raise unknown_name("MaMuJoCo task", name, NAMES + tuple(ALIASES))
    check_options(name, **overrides)
    if partition not in TASKS[robot].graph.partitions:
        raise unknown_name(f"{robot} partition", partition, TASKS[robot].graph.partitions)
    return MaMuJoCoEnv(name, TASKS[robot], partition, **overrides)
