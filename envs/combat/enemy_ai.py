"""The built-in AI: attack the nearest enemy in range, keep a target, otherwise advance.

It chooses actions in the agents' own action codes (`engine.ACTION_*`), so the same rules can
drive either side: the enemies in every env step, or the allies (`CombatEnv.heuristic_actions`)
for tests and baselines. For each living unit (targets are the units its weapon reaches: ground-
only weapons ignore Medivacs):
  - if its previous target is alive and within its attack range (SMACv2's centre-to-centre
    `shoot_range`), attack it again;
  - else attack the nearest target in range;
  - else move toward the nearest target along the axis with the larger gap (advance);
  - with no target left, stop.
A Medivac's targets are its own side's damaged biological units; with none damaged it follows
the nearest living non-Medivac friend and stops within `FOLLOW_DISTANCE`.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs.combat import engine as E
from envs.combat.units import RaceTable

FOLLOW_DISTANCE = 3.0


def toward(delta: jax.Array) -> jax.Array:
    """`[K, 2]` displacement -> `[K]` move action along its dominant axis."""
    dx, dy = delta[:, 0], delta[:, 1]
    vertical = jnp.where(dy >= 0, 2, 3)
    horizontal = jnp.where(dx >= 0, 4, 5)
    return jnp.where(jnp.abs(dy) >= jnp.abs(dx), vertical, horizontal).astype(jnp.int32)


def ai_actions(table: RaceTable, units: E.Units, last_actions: jax.Array, n: int, m: int,
               side: int) -> jax.Array:
    """Actions `[K]` for the K units of `side` (0: allies, K = n; 1: enemies, K = m).

    Args:
      table: the race's stat arrays.
      units: `[U]` both sides' units.
      last_actions: `[U]` previous action codes of every unit (the kept target lives there).
      n, m: number of allies and enemies (static).
      side: which side to act for (static).
    """
    rows = np.arange(n) if side == 0 else np.arange(n, n + m)
    other = np.arange(n, n + m) if side == 0 else np.arange(n)
    own = rows
    alive = units.health > 0
    t = units.utype
    heals = jnp.asarray(table.is_healer)[t[rows]]                               # [K]
    shoot = jnp.asarray(table.shoot_range)[t[rows]]

    diff_other = units.pos[other][None, :, :] - units.pos[rows][:, None, :]    # [K, O, 2]
    diff_own = units.pos[own][None, :, :] - units.pos[rows][:, None, :]        # [K, K, 2]
    dist_other = jnp.sqrt(jnp.sum(diff_other ** 2, axis=-1))
    dist_own = jnp.sqrt(jnp.sum(diff_own ** 2, axis=-1))

    has_healers = bool(table.is_healer.any())
    # A fighter's candidates: the other side's living units its weapon reaches (no Medivac for
    # a Marauder, Zealot, Zergling or Baneling).
    reaches = jnp.asarray(table.can_hit)[t[rows][:, None], t[other][None, :]]
    fighters_view = alive[other][None, :] & reaches
    if has_healers:
        # Candidates per row: enemies for fighters, hurt friends for healers; one padded width.
        max_health = jnp.asarray(table.max_health)[t[own]]
        not_self = ~np.eye(len(rows), dtype=bool)
        healable = jnp.asarray(table.healable)[t[own]] & alive[own]
        hurt = healable & (units.health[own] < max_health)
        width = max(n, m)

        def pad(x, fill):
            widths = ((0, 0), (0, width - x.shape[1])) + ((0, 0),) * (x.ndim - 2)
            return jnp.pad(x, widths, constant_values=fill)

        cand = jnp.where(heals[:, None], pad(hurt[None, :] & not_self, False),
                         pad(fighters_view, False))
        dist = jnp.where(heals[:, None], pad(dist_own, jnp.inf), pad(dist_other, jnp.inf))
        diff = jnp.where(heals[:, None, None], pad(diff_own, 0.0), pad(diff_other, 0.0))
    else:
        width = len(other)
        cand, dist, diff = fighters_view, dist_other, diff_other

    in_range = cand & (dist <= shoot[:, None])
    prev = last_actions[rows] - E.NUM_NON_TARGET
    prev_ok = (prev >= 0) & jnp.take_along_axis(in_range, jnp.clip(prev, 0, width - 1)[:, None],
                                                axis=1)[:, 0]
    nearest_in_range = jnp.argmin(jnp.where(in_range, dist, jnp.inf), axis=1)
    attack_j = jnp.where(prev_ok, prev, nearest_in_range)
    attack = prev_ok | jnp.any(in_range, axis=1)

    nearest = jnp.argmin(jnp.where(cand, dist, jnp.inf), axis=1)
    has_cand = jnp.any(cand, axis=1)
    advance = toward(jnp.take_along_axis(diff, nearest[:, None, None], axis=1)[:, 0])

    if has_healers:
        # Healers with nobody hurt follow the nearest living fighter.
        friend = healable[None, :] & not_self
        friend_dist = jnp.where(friend, dist_own, jnp.inf)
        nearest_friend = jnp.argmin(friend_dist, axis=1)
        closest = jnp.min(friend_dist, axis=1)
        far = jnp.isfinite(closest) & (closest > FOLLOW_DISTANCE)
        follow = toward(jnp.take_along_axis(diff_own, nearest_friend[:, None, None],
                                            axis=1)[:, 0])
        idle = jnp.where(heals & far, follow, E.ACTION_STOP)
    else:
        idle = jnp.full(len(rows), E.ACTION_STOP)

    act = jnp.where(attack, E.NUM_NON_TARGET + attack_j, jnp.where(has_cand, advance, idle))
    return jnp.where(alive[rows], act, E.ACTION_NOOP).astype(jnp.int32)
