"""The combat engine: one env step (8 game loops) of movement, attacks, heals and shields.

Every unit of both sides lives in one array axis of size U = n + m: allies `[0, n)`, enemies
`[n, n + m)`. Both sides act through the same discrete action codes (see `ACTION_*`): the agents'
actions for the allies, the built-in AI's for the enemies. Target j of an attack refers to the
j-th unit of the other side; of a heal (Medivac), to the j-th unit of its own side.

Order within a step (all units simultaneously):
  1. movement: move actions go `speed * dt` in their direction; a unit ordered to attack a target
     beyond its reach closes in (at most `speed * dt`), as SC2 does for an attack order;
  2. attacks and heals from the new positions: a unit fires when its target is within
     `attack_range + both radii` and its cooldown ends within the step; damage goes to shields
     first; splash (Colossus around the target, Baneling around itself) hits every enemy unit in
     the disc; a Baneling dies when it bursts; Medivacs heal `heal_rate * dt`, paid in energy;
  3. shields regenerate after `SHIELD_REGEN_DELAY` seconds without damage; energy regenerates.
Cooldowns run in continuous time, so fire rates match the stat table whatever the step length.
"""
from __future__ import annotations

from typing import Tuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.combat import units as U
from envs.combat.units import RaceTable

ACTION_NOOP = 0
ACTION_STOP = 1
ACTION_MOVE_FIRST = 2      # 2 north (+y), 3 south (-y), 4 east (+x), 5 west (-x)
NUM_MOVES = 4
NUM_NON_TARGET = 6         # actions 6 + j target unit j
MOVE_DIRECTIONS = np.array(
    [[0, 0], [0, 0], [0, 1], [0, -1], [1, 0], [-1, 0]], dtype=np.float32
)
REACH_TOLERANCE = 1e-3


@struct.dataclass
class Units:
    """Both sides' units (`[U]` each, positions `[U, 2]`).

    Attributes:
      pos: map coordinates.
      health, shield: current hit points and shields (0 health = dead).
      cooldown: seconds until the weapon is ready (>= 0).
      energy: Medivac energy (0 for other units).
      since_damage: seconds since the unit last took damage (shield regeneration).
      utype: type index into the race's table, int32.
    """

    pos: jax.Array
    health: jax.Array
    shield: jax.Array
    cooldown: jax.Array
    energy: jax.Array
    since_damage: jax.Array
    utype: jax.Array


def spawn(table: RaceTable, pos: jax.Array, utype: jax.Array, u: jax.Array) -> Units:
    """Units at full health, with initial cooldown `u * max cooldown` for uniforms `u` `[U]`
    (a random phase breaks the symmetry of mirrored starts).
    """
    max_cd = jnp.asarray(table.cooldown)[utype]
    is_healer = jnp.asarray(table.is_healer)[utype]
    return Units(
        pos=pos,
        health=jnp.asarray(table.max_health)[utype],
        shield=jnp.asarray(table.max_shield)[utype],
        cooldown=u * max_cd,
        energy=jnp.where(is_healer, U.MEDIVAC_START_ENERGY, 0.0),
        since_damage=jnp.full(utype.shape, U.SHIELD_REGEN_DELAY),
        utype=utype,
    )


def pairwise_distance(pos: jax.Array) -> jax.Array:
    """`[U, 2]` -> `[U, U]` Euclidean distances."""
    diff = pos[:, None, :] - pos[None, :, :]
    return jnp.sqrt(jnp.sum(diff * diff, axis=-1))


def side_of(n: int, m: int) -> np.ndarray:
    """`[U]` static side index: 0 for allies, 1 for enemies."""
    return np.concatenate([np.zeros(n, np.int32), np.ones(m, np.int32)])


def resolve_targets(table: RaceTable, utype: jax.Array, actions: jax.Array, n: int, m: int
                    ) -> Tuple[jax.Array, jax.Array]:
    """Global target index `[U]` of each unit's action and whether it names a real unit `[U]`."""
    side = side_of(n, m)
    j = actions - NUM_NON_TARGET
    heals = jnp.asarray(table.is_healer)[utype]
    own_offset, other_offset = np.where(side == 0, 0, n), np.where(side == 0, n, 0)
    own_count, other_count = np.where(side == 0, n, m), np.where(side == 0, m, n)
    offset = jnp.where(heals, own_offset, other_offset)
    count = jnp.where(heals, own_count, other_count)
    valid = (j >= 0) & (j < count)
    return jnp.clip(offset + j, 0, n + m - 1), valid


def step_units(table: RaceTable, units: Units, actions: jax.Array, n: int, m: int,
               dt: float = U.STEP_SECONDS) -> Tuple[Units, jax.Array, jax.Array]:
    """Advance every unit by one env step.

    Args:
      table: the race's stat arrays.
      units: `[U]` units before the step.
      actions: `[U]` int32 action codes (allies' from the agents, enemies' from the AI).
      n, m: number of allies and enemies (static).
      dt: game seconds per env step.
    Returns:
      (units after the step, fired `[U]` bool (attacked or healed), target `[U]` int32).
    """
    num = n + m
    idx = jnp.arange(num)
    side = side_of(n, m)
    t = units.utype
    alive = units.health > 0
    speed = jnp.asarray(table.speed)[t]
    radius = jnp.asarray(table.radius)[t]
    heals = jnp.asarray(table.is_healer)[t]

    target, named = resolve_targets(table, t, actions, n, m)
    wants = alive & named & alive[target] & (target != idx)
    reach = jnp.asarray(table.attack_range)[t] + radius + radius[target]

    # 1. movement
    to_target = units.pos[target] - units.pos
    dist_target = jnp.sqrt(jnp.sum(to_target * to_target, axis=-1))
    chase_len = jnp.clip(dist_target - reach + 0.5 * REACH_TOLERANCE, 0.0, speed * dt)
    chase = to_target / jnp.maximum(dist_target, 1e-6)[:, None] * chase_len[:, None]
    is_move = (actions >= ACTION_MOVE_FIRST) & (actions < NUM_NON_TARGET)
    direction = jnp.asarray(MOVE_DIRECTIONS)[jnp.clip(actions, 0, NUM_NON_TARGET - 1)]
    step = jnp.where(is_move[:, None], direction * (speed * dt)[:, None],
                     jnp.where(wants[:, None], chase, 0.0))
    pos = jnp.clip(units.pos + jnp.where(alive[:, None], step, 0.0), 0.0, U.MAP_SIZE)

    # 2. attacks and heals
    dist = pairwise_distance(pos)
    in_reach = dist[idx, target] <= reach + REACH_TOLERANCE
    ready = units.cooldown < dt
    fire = wants & in_reach & ready & ~heals
    heal = wants & in_reach & heals

    hit_target = idx[None, :] == target[:, None]                              # [U, U]
    splash_r = jnp.asarray(table.splash_radius)[t]
    centre_dist = jnp.where(jnp.asarray(table.splash_on_self)[t][:, None], dist, dist[target])
    enemy_of = side[:, None] != side[None, :]
    splashed = (splash_r[:, None] > 0) & (centre_dist <= splash_r[:, None]) & enemy_of
    hits = fire[:, None] & (hit_target | splashed) & alive[None, :]
    damage = jnp.asarray(table.damage)[t[:, None], t[None, :]]
    incoming = jnp.sum(jnp.where(hits, damage, 0.0), axis=0)                  # [U]

    shield_loss = jnp.minimum(units.shield, incoming)
    max_health = jnp.asarray(table.max_health)[t]
    missing = max_health[target] - units.health[target]
    heal_amount = jnp.where(
        heal,
        jnp.minimum(jnp.minimum(jnp.asarray(table.heal_rate)[t] * dt,
                                units.energy * U.MEDIVAC_HP_PER_ENERGY), missing),
        0.0,
    )
    healed = jnp.sum(jnp.where(hit_target, heal_amount[:, None], 0.0), axis=0)
    health = jnp.clip(units.health - (incoming - shield_loss) + healed, 0.0, max_health)
    burst = fire & jnp.asarray(table.splash_on_self)[t]
    health = jnp.where(alive & ~burst, health, 0.0)

    # 3. shields, energy, cooldowns
    damaged = incoming > 0
    since = jnp.where(damaged, 0.0, units.since_damage + dt)
    regen = jnp.where(since >= U.SHIELD_REGEN_DELAY, U.SHIELD_REGEN_PER_SECOND * dt, 0.0)
    shield = jnp.minimum(units.shield - shield_loss + regen, jnp.asarray(table.max_shield)[t])
    shield = jnp.where(health > 0, shield, 0.0)
    energy = jnp.where(
        heals & (health > 0),
        jnp.clip(units.energy - heal_amount / U.MEDIVAC_HP_PER_ENERGY
                 + U.MEDIVAC_ENERGY_PER_SECOND * dt, 0.0, U.MEDIVAC_MAX_ENERGY),
        0.0,
    )
    max_cd = jnp.asarray(table.cooldown)[t]
    cooldown = jnp.where(fire, units.cooldown + max_cd - dt,
                         jnp.maximum(units.cooldown - dt, 0.0))
    new = Units(pos=pos, health=health, shield=shield, cooldown=cooldown, energy=energy,
                since_damage=since, utype=t)
    return new, fire | heal, jnp.where(wants, target, -1)
