"""The nine scenarios: unit-mix sampling per race and SMACv2's start positions.

Follows oxwhirl/smacv2 `smacv2/env/starcraft2/distributions.py`:
  - `WeightedTeamsDistribution`: each ally's type is drawn with the race's weights; enemies
    mirror the allies' types one for one; extra enemies (10_vs_11) are drawn with the same
    weights (not left at a default type, the SMAX bug). A team made only of the race's
    exception type (Medivac, Baneling) is redrawn, so the one extra enemy of terran/zerg 10_vs_11
    is never a Medivac/Baneling, while the protoss one may be a Colossus.
  - `SurroundedAndReflectPositionDistribution` with p = 0.5:
    reflect: allies uniform in x in [0, 15], y in [0, 32]; the first n enemies are their mirror
      images in x = 16, extra enemies uniform in x in [16, 32];
    surrounded: allies at the map centre; enemies split into 1-4 groups, each on its own
      diagonal at a uniform fraction of the way from the corner to a point 2 units off the centre.
Units spawned on one point are spread by a small uniform jitter (SC2 pushes them apart on
spawn; this engine has no collisions).

Every function here maps uniforms in [0, 1) to a draw; `sample_start` takes all of an episode's
uniforms from one `jax.random.uniform` call (random bits are the dearest part of a reset on CPU).
"""
from __future__ import annotations

import dataclasses
import itertools
from typing import Tuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.combat.units import MAP_SIZE

RACES = ("protoss", "terran", "zerg")
SIZES = {"5_vs_5": (5, 5), "10_vs_10": (10, 10), "10_vs_11": (10, 11)}
P_REFLECT = 0.5
SURROUND_OFFSET = 2.0
MAX_GROUPS = 4
SPAWN_JITTER = 0.5   # half-width of the uniform spread around a spawn point
TEAM_TRIES = 4


@dataclasses.dataclass(frozen=True)
class Scenario:
    name: str
    race: str
    num_allies: int
    num_enemies: int


def scenario(name: str) -> Scenario:
    """Parse `{race}_{n}_vs_{m}` into a Scenario (the caller validates the name)."""
    race, size = name.split("_", 1)
    n, m = SIZES[size]
    return Scenario(name=name, race=race, num_allies=n, num_enemies=m)


# Every ordering of the four diagonals (a uniform permutation is a uniform row of this).
PERMUTATIONS = np.array(list(itertools.permutations(range(MAX_GROUPS))), dtype=np.int32)


def categorical(u: jax.Array, weights: jax.Array) -> jax.Array:
    """Inverse-CDF draw: uniforms `[...]`, weights `[T]` (need not sum to 1) -> int32 `[...]`."""
    cdf = jnp.cumsum(weights) / jnp.sum(weights)
    return jnp.sum(u[..., None] >= cdf[:-1], axis=-1).astype(jnp.int32)


def team_uniforms(k: int) -> int:
    """Number of uniforms `sample_team` needs for a team of k."""
    return (TEAM_TRIES + 1) * k


def sample_team(u: jax.Array, weights: np.ndarray, exception: np.ndarray, k: int) -> jax.Array:
    """`[k]` types drawn with `weights` `[T]`, redrawn while every member is an exception type.

    Rejection over `TEAM_TRIES` candidate teams; if all are rejected (odds <= 0.1^TEAM_TRIES),
    the team is drawn from the non-exception types, which is the same conditional law for k = 1.
    `u` holds `team_uniforms(k)` uniforms.
    """
    w = jnp.asarray(weights)
    tries = categorical(u[:TEAM_TRIES * k].reshape(TEAM_TRIES, k), w)
    if not exception.any():
        return tries[0]
    ok = ~jnp.all(jnp.asarray(exception)[tries], axis=1)                    # [TEAM_TRIES]
    fallback = categorical(u[TEAM_TRIES * k:], jnp.where(jnp.asarray(exception), 0.0, w))
    return jnp.where(jnp.any(ok), tries[jnp.argmax(ok)], fallback)


def sample_types(u: jax.Array, weights: np.ndarray, exception: np.ndarray, n: int, m: int
                 ) -> Tuple[jax.Array, jax.Array]:
    """Ally types `[n]`; enemy types `[m]` mirror them, extra enemies drawn as their own group.

    `u` holds `team_uniforms(n) + team_uniforms(max(m - n, 0))` uniforms.
    """
    ally = sample_team(u[:team_uniforms(n)], weights, exception, n)
    if m <= n:
        return ally, ally[:m]
    extra = sample_team(u[team_uniforms(n):], weights, exception, m - n)
    return ally, jnp.concatenate([ally, extra])


def reflect_positions(u: jax.Array, n: int, m: int) -> Tuple[jax.Array, jax.Array]:
    """Allies `[n, 2]` on the left half, enemies `[m, 2]` mirrored (extras on the right half).

    `u` holds `2 * max(n, m)` uniforms.
    """
    half = MAP_SIZE / 2
    ally = u[:2 * n].reshape(n, 2) * jnp.array([half - 1, MAP_SIZE])
    mirrored = jnp.stack([MAP_SIZE - ally[:, 0], ally[:, 1]], axis=-1)
    if m <= n:
        return ally, mirrored[:m]
    extra = u[2 * n:2 * m].reshape(m - n, 2) * jnp.array([half, MAP_SIZE])
    return ally, jnp.concatenate([mirrored, extra + jnp.array([half, 0.0])])


def surrounded_positions(u: jax.Array, n: int, m: int) -> Tuple[jax.Array, jax.Array]:
    """Allies `[n, 2]` at the centre, enemies `[m, 2]` in 1-4 groups along the diagonals.

    `u` holds `m + MAX_GROUPS + 2` uniforms.
    """
    c, o = MAP_SIZE / 2, SURROUND_OFFSET
    near_centre = jnp.array([[c - o, c - o], [c - o, c + o], [c + o, c + o], [c + o, c - o]])
    corners = jnp.array([[0.0, 0.0], [0.0, MAP_SIZE], [MAP_SIZE, MAP_SIZE], [MAP_SIZE, 0.0]])
    n_groups = 1 + jnp.floor(u[0] * MAX_GROUPS).astype(jnp.int32)
    # Each enemy joins one of the n_groups groups uniformly (SMACv2: multinomial, equal odds).
    group = jnp.floor(u[1:1 + m] * n_groups).astype(jnp.int32)
    t = u[1 + m:1 + m + MAX_GROUPS]
    perm = jnp.asarray(PERMUTATIONS)[jnp.floor(u[1 + m + MAX_GROUPS] * len(PERMUTATIONS))
                                     .astype(jnp.int32)]
    points = near_centre[perm] * t[:, None] + corners[perm] * (1 - t[:, None])
    return jnp.full((n, 2), c), points[group]


def sample_positions(u: jax.Array, n: int, m: int, p_reflect: float = P_REFLECT
                     ) -> Tuple[jax.Array, jax.Array]:
    """SMACv2 `surrounded_and_reflect` start positions, jittered: `[n, 2]`, `[m, 2]`.

    `p_reflect` is the probability of the reflect layout (1.0: always reflect, 0.0: always
    surrounded). `u` holds `position_uniforms(n, m)` uniforms.
    """
    k_reflect, k_surround = 2 * max(n, m), m + MAX_GROUPS + 2
    reflect = u[0] < p_reflect
    u = u[1:]
    ally_r, enemy_r = reflect_positions(u[:k_reflect], n, m)
    u = u[k_reflect:]
    ally_s, enemy_s = surrounded_positions(u[:k_surround], n, m)
    u = u[k_surround:]
    ally = jnp.where(reflect, ally_r, ally_s)
    enemy = jnp.where(reflect, enemy_r, enemy_s)
    jitter = (u[:2 * (n + m)].reshape(n + m, 2) * 2 - 1) * SPAWN_JITTER
    pos = jnp.clip(jnp.concatenate([ally, enemy]) + jitter, 0.0, MAP_SIZE)
    return pos[:n], pos[n:]


def position_uniforms(n: int, m: int) -> int:
    return 1 + 2 * max(n, m) + m + MAX_GROUPS + 2 + 2 * (n + m)


def sample_start(key: jax.Array, weights: np.ndarray, exception: np.ndarray, n: int, m: int,
                 p_reflect: float = P_REFLECT) -> Tuple[jax.Array, jax.Array]:
    """One episode's start from one key: types `[n + m]` and positions `[n + m, 2]`."""
    k_types = team_uniforms(n) + team_uniforms(max(m - n, 0))
    k_pos = position_uniforms(n, m)
    u = jax.random.uniform(key, (k_types + k_pos,))
    ally_t, enemy_t = sample_types(u[:k_types], weights, exception, n, m)
    ally_p, enemy_p = sample_positions(u[k_types:], n, m, p_reflect)
    return jnp.concatenate([ally_t, enemy_t]), jnp.concatenate([ally_p, enemy_p])
