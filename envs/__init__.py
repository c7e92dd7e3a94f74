"""Environments: one registry for every task.

    import envs
    env = envs.make("halfcheetah_2x3", physics="faithful", reward="sparse")
    envs.names()   # every valid name

Families register here by name prefix; each family module provides `NAMES`, `ALIASES`,
`OPTIONS` (the overrides it takes, `envs.core.Option`), `check_options(name, **overrides)` and
`make(name, **overrides)`. Imports are lazy so that using one family does not import the other.
"""
from __future__ import annotations

import importlib
from typing import Dict, List, Tuple

from envs.core import EnvState, UnknownNameError, unknown_name

__all__ = ["EnvState", "UnknownNameError", "make", "names", "family_of", "check_options"]

# family module -> the names it serves (kept here so `names()` needs no heavy import).
_FAMILIES: Dict[str, Tuple[str, ...]] = {
    "envs.mamujoco": (
        "halfcheetah_2x3", "halfcheetah_6x1", "hopper_3x1", "swimmer_2x1", "reacher_2x1",
        "walker2d_2x3", "ant_2x4", "ant_2x4d", "ant_4x2", "humanoid_9_8", "humanoidstandup_9_8",
    ),
    "envs.combat": tuple(
        f"{race}_{size}"
        for race in ("protoss", "terran", "zerg")
        for size in ("5_vs_5", "10_vs_10", "10_vs_11")
    ),
    # two tiny cooperative tasks for fast trainer tests (envs/toy.py)
    "envs.toy": ("toy_continuous", "toy_discrete"),
}

# short names: ENV=halfcheetah means the default split.
ALIASES: Dict[str, str] = {
    "halfcheetah": "halfcheetah_2x3",
    "hopper": "hopper_3x1",
    "swimmer": "swimmer_2x1",
    "reacher": "reacher_2x1",
    "walker2d": "walker2d_2x3",
    "ant": "ant_2x4",
    "humanoid": "humanoid_9_8",
    "humanoidstandup": "humanoidstandup_9_8",
    # mamujoco_v1's (and MABrax's) spelling of the Humanoids' partition (quote it in a shell)
    "humanoid_9|8": "humanoid_9_8",
    "humanoidstandup_9|8": "humanoidstandup_9_8",
}


def names() -> List[str]:
    """Every valid task name (aliases excluded)."""
    return [n for family in _FAMILIES.values() for n in family]


def resolve(name: str) -> str:
    """Canonical task name for `name` or an alias; raises UnknownNameError listing valid ones."""
    name = ALIASES.get(name, name)
    if name not in names():
        raise unknown_name("environment", name, names() + list(ALIASES))
    return name


def family_of(name: str) -> str:
    """Module path of the family serving `name` (e.g. 'envs.mamujoco')."""
    name = resolve(name)
    return next(mod for mod, fam in _FAMILIES.items() if name in fam)


def make(name: str, **overrides):
    """Build the environment `name` (or an alias) with keyword overrides of its defaults."""
    canonical = resolve(name)
    module = importlib.import_module(family_of(canonical))
    return module.make(canonical, **overrides)


def check_options(name: str, **overrides) -> None:
    """Check every override's name and value for `name` before anything is built, against its
    family's `OPTIONS`: raises `envs.core.UnknownOptionError` (a TypeError) for an option the
    family does not have, `envs.core.OptionError` (a ValueError) for a value it cannot take."""
    canonical = resolve(name)
    importlib.import_module(family_of(canonical)).check_options(canonical, **overrides)
