"""Layout of the combat grid's interpretable episode features (`EnvState.features`).

These are the inputs of the preference judges (the paper's Appendix B.2 prompt: remaining health
of each ally and enemy, deaths on both sides, episode length). The layout is a flat float32
vector so that it can sit in the trainer's episode ring buffer; this module is the one place that
knows where each field lives. Works on numpy and jax arrays alike, with any leading batch axes.

Layout for `n` allies and `m` enemies (`F = 3n + 3m + 4`):

    ally_type[n]     index into RACE_UNITS[race] (float, e.g. 0., 1., 2.)
    ally_health[n]   remaining health / max health, in [0, 1]
    ally_shield[n]   remaining shield / max shield, in [0, 1] (0 for units without shields)
    enemy_type[m]    likewise for enemies
    enemy_health[m]
    enemy_shield[m]
    ally_deaths      number of dead allies
    enemy_deaths     number of dead enemies
    steps            episode length in env steps
    lost             1.0 if the episode was lost (the enemy won), else 0.0
    won              1.0 if every enemy fighter died while an ally fighter lives, else 0.0

`lost` and `won` are the last two entries for every n, m (`sparse_return` reads them); neither is
set for a draw (both sides wiped out in one step, protoss/zerg) or a time-out.
"""
from __future__ import annotations

from typing import Dict, Tuple

# Unit types per race, in the order their type index uses (SMACv2 `sc2_gen_*.yaml` unit mixes).
RACE_UNITS: Dict[str, Tuple[str, ...]] = {
    "protoss": ("stalker", "zealot", "colossus"),
    "terran": ("marine", "marauder", "medivac"),
    "zerg": ("zergling", "hydralisk", "baneling"),
}

_PER_UNIT = ("type", "health", "shield")
_SCALARS = ("ally_deaths", "enemy_deaths", "steps", "lost", "won")


def num_features(n_allies: int, n_enemies: int) -> int:
    """Length F of the feature vector."""
    return len(_PER_UNIT) * (n_allies + n_enemies) + len(_SCALARS)


def feature_names(n_allies: int, n_enemies: int) -> Tuple[str, ...]:
    """Name of every entry, e.g. `ally_health_3`, `enemy_type_0`, `won`."""
    names = []
    for side, count in (("ally", n_allies), ("enemy", n_enemies)):
        for field in _PER_UNIT:
            names += [f"{side}_{field}_{j}" for j in range(count)]
    return tuple(names) + _SCALARS


def unpack(features, n_allies: int, n_enemies: int) -> Dict[str, object]:
    """Split `[..., F]` features into named fields (`[..., n]`, `[..., m]` or `[...]`)."""
    if features.shape[-1] != num_features(n_allies, n_enemies):
        raise ValueError(
            f"features have {features.shape[-1]} entries, expected "
            f"{num_features(n_allies, n_enemies)} for {n_allies} allies and {n_enemies} enemies"
        )
    out: Dict[str, object] = {}
    start = 0
    for side, count in (("ally", n_allies), ("enemy", n_enemies)):
        for field in _PER_UNIT:
            out[f"{side}_{field}"] = features[..., start:start + count]
            start += count
    for field in _SCALARS:
        out[field] = features[..., start]
        start += 1
    return out


def sparse_return(features):
    """`[..., F]` -> `[...]` SMACv2's sparse episode return: +1 won, -1 lost, 0 otherwise (draw
    or time-out; an env built with `timeout_reward=-1` scores its time-outs -1 instead)."""
    return features[..., -1] - features[..., -2]


def pack(ally_type, ally_health, ally_shield, enemy_type, enemy_health, enemy_shield,
         ally_deaths, enemy_deaths, steps, lost, won):
    """Inverse of `unpack` for one episode: `[n]`/`[m]` arrays and `[]` scalars -> `[F]` float32.

    Uses jax.numpy, so it runs inside jit (the combat env calls it every step).
    """
    import jax.numpy as jnp

    rows = [ally_type, ally_health, ally_shield, enemy_type, enemy_health, enemy_shield]
    scalars = [ally_deaths, enemy_deaths, steps, lost, won]
    return jnp.concatenate(
        [jnp.asarray(r, jnp.float32).reshape(-1) for r in rows]
        + [jnp.asarray(s, jnp.float32).reshape(1) for s in scalars]
    )
