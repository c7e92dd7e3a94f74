"""The combat engine: one env step (8 game loops) of movement, attacks, heals and shields.

Every unit of both sides lives in one array axis of size U = n + m: allies `[0, n)`, enemies
`[n, n + m)`. Both sides act through the same discrete action codes (see `ACTION_*`): the agents'
actions for the allies, the built-in AI's for the enemies. Target j of an attack refers to the
j-th unit of the other side; of a heal (Medivac), to the j-th unit of its own side.

Order within a step:
  1. movement (all units at once): move actions go `speed * dt` in their direction; a unit
     ordered to attack a target beyond its reach closes in (at most `speed * dt`), as SC2 does
     for an attack order;
  2. attacks, one at a time in game-time order: a unit that can fire (target alive, within
     `attack_range + both radii`, weapon reachable: ground-only weapons never hit air units)
     fires at the moment its cooldown ends, `cooldown` seconds into the step; shots at the same
     moment (e.g. every ready weapon, cooldown 0) go in a uniformly random order drawn per step,
     so neither side is favoured. A shot is skipped when its shooter or its target died earlier
     in the step (the shooter's weapon stays ready). Each hit goes to shields first (shield armor
     0), the rest, minus the unit's armor (at least 0.5), to health; splash (Colossus around the
     target, Baneling around itself) hits every enemy unit in the disc; a Baneling dies when it
     bursts, and a Baneling killed before it burst bursts where it dies (a burst that kills
     another Baneling sets off that one after the next shot);
  3. heals of the Medivacs still alive, on targets still alive: `heal_rate * dt`, paid in energy,
     started only with `MEDIVAC_HEAL_MIN_ENERGY`; heals do not stack (one Medivac per target,
     the lowest index, heals);
  4. shields regenerate after `SHIELD_REGEN_DELAY` seconds without damage; energy regenerates.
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


def spawn(table: RaceTable, pos: jax.Array, utype: jax.Array) -> Units:
    """Units `[U]` at full health and shields, weapons ready (cooldown 0, as in SC2)."""
    is_healer = jnp.asarray(table.is_healer)[utype]
    return Units(
        pos=pos,
        health=jnp.asarray(table.max_health)[utype],
        shield=jnp.asarray(table.max_shield)[utype],
        cooldown=jnp.zeros(utype.shape),
        energy=jnp.where(is_healer, U.MEDIVAC_START_ENERGY, 0.0).astype(jnp.float32),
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


MAX_HITS = 2                # the most hits one attack has (Zealot, Colossus)
BURST_FLUSH = 3             # extra rounds after the last shot for Baneling burst chains


def apply_hits(health: jax.Array, shield: jax.Array, raw: jax.Array, hits: jax.Array,
               armor: jax.Array, mask: jax.Array) -> Tuple[jax.Array, jax.Array]:
    """`hits` hits of `raw` damage on the units where `mask` `[U]`: shields first, then health.

    A hit's part beyond the shields loses the unit's armor (at least `MIN_DAMAGE` is dealt);
    shield damage is not reduced (shield armor 0). All arrays `[U]` except `hits` `[]`.
    """
    for h in range(MAX_HITS):
        on = mask & (h < hits) & (health > 0)
        to_shield = jnp.where(on, jnp.minimum(shield, raw - U.SHIELD_ARMOR), 0.0)
        rest = raw - U.SHIELD_ARMOR - to_shield
        hull = jnp.where(on & (rest > 0), jnp.maximum(rest - armor, U.MIN_DAMAGE), 0.0)
        shield = shield - to_shield
        health = jnp.maximum(health - hull, 0.0)
    return health, shield


@struct.dataclass
class Shots:
    """A step's attacks, ready to resolve (`U` units; `[U, U]` arrays are shooter x struck unit).

    Attributes:
      order: `[U]` int32 shooters in fire order (units that cannot fire last).
      can_fire: `[U]` the unit fires this step if it and its target are still alive.
      target: `[U]` global target index.
      struck: `[U, U]` units the shot would hit (target, splash; only enemies it can hit).
      raw: `[U, U]` damage of one hit.
      hits: `[U]` hits per attack.
      armor: `[U]` each unit's armor.
      self_burst: `[U]` Banelings (burst around themselves, die doing it).
      alive: `[U]` alive at the start of the step.
      burst_damage: `[U, U]` damage of each Baneling's death burst on each unit.
    """

    order: jax.Array
    can_fire: jax.Array
    target: jax.Array
    struck: jax.Array
    raw: jax.Array
    hits: jax.Array
    armor: jax.Array
    self_burst: jax.Array
    alive: jax.Array
    burst_damage: jax.Array


def _dying(shots: Shots, health: jax.Array, burst: jax.Array) -> jax.Array:
    """`[U]` Banelings killed (not burst) whose death burst is still to come."""
    return shots.self_burst & shots.alive & (health <= 0) & ~burst


def _link(shots: Shots, has_banelings: bool, carry, s):
    """One link of the fire order: shooter `s` fires if `shots.can_fire[s]` and it and its
    target are still alive (`s < 0`: no shot), then pending death bursts go off (one chain link).
    `carry` = `(health, shield, hit_by, fired, burst)`, each `[U]`."""
    health, shield, hit_by, fired, burst = carry
    idx = jnp.arange(health.shape[0])
    real = s >= 0
    s = jnp.maximum(s, 0)
    go = real & shots.can_fire[s] & (health[s] > 0) & (health[shots.target[s]] > 0)
    mask = shots.struck[s] & go & (health > 0)
    health, shield = apply_hits(health, shield, shots.raw[s], shots.hits[s], shots.armor, mask)
    hit_by = hit_by | mask
    fired = fired | (go & (idx == s))
    if has_banelings:
        bursts_now = go & shots.self_burst[s] & (idx == s)
        health = jnp.where(bursts_now, 0.0, health)
        burst = burst | bursts_now
        dying = _dying(shots, health, burst)
        incoming = jnp.sum(jnp.where(dying[:, None], shots.burst_damage, 0.0), axis=0)
        hit_by = hit_by | ((incoming > 0) & (health > 0))
        health = jnp.maximum(health - incoming, 0.0)
        burst = burst | dying
    return health, shield, hit_by, fired, burst


def _links(shots: Shots, has_banelings: bool) -> jax.Array:
    """`[L]` int32 the reference's links: the U shooters in fire order, then `BURST_FLUSH`
    shot-less links (-1) for burst chains when the race has Banelings."""
    if not has_banelings:
        return shots.order
    return jnp.concatenate([shots.order, jnp.full(BURST_FLUSH, -1, jnp.int32)])


def resolve_shots(shots: Shots, health: jax.Array, shield: jax.Array, has_banelings: bool
                  ) -> Tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Resolve the step's shots in fire order: `(health, shield, hit_by, fired)`, each `[U]`.

    The links of `resolve_shots_sequential` in the same order, stopped as soon as every link
    left is a no-op: after the last unit that can fire (they come first in `shots.order`) once
    no death burst is pending. A link without a shot and without a pending burst changes
    nothing (no mask, zero damage), so the results are the same bit for bit; under `vmap` the
    `while_loop` runs as many links as the batch's busiest env needs instead of all U (+ 3).
    """
    num = health.shape[0]
    links = _links(shots, has_banelings)
    shooting = jnp.sum(shots.can_fire.astype(jnp.int32))

    def more(state):
        k, carry = state
        left = k < shooting
        if has_banelings:
            left = left | (jnp.any(_dying(shots, carry[0], carry[4])) & (k < links.shape[0]))
        return left

    def body(state):
        k, carry = state
        s = jnp.where(k < shooting, links[jnp.minimum(k, links.shape[0] - 1)], -1)
        return k + 1, _link(shots, has_banelings, carry, s)

    init = (health, shield, jnp.zeros(num, bool), jnp.zeros(num, bool), jnp.zeros(num, bool))
    _, (health, shield, hit_by, fired, _) = jax.lax.while_loop(more, body, (0, init))
    return health, shield, hit_by, fired


def resolve_shots_sequential(shots: Shots, health: jax.Array, shield: jax.Array,
                             has_banelings: bool
                             ) -> Tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """The reference resolution (the semantics in the module docstring, step 2): a `lax.scan`
    over every link, U shooters in fire order (+ `BURST_FLUSH` burst links). Same outputs as
    `resolve_shots`."""
    num = health.shape[0]
    init = (health, shield, jnp.zeros(num, bool), jnp.zeros(num, bool), jnp.zeros(num, bool))
    (health, shield, hit_by, fired, _), _ = jax.lax.scan(
        lambda carry, s: (_link(shots, has_banelings, carry, s), None), init,
        _links(shots, has_banelings))
    return health, shield, hit_by, fired


def fire_order(moment: jax.Array, tie: jax.Array) -> jax.Array:
    """`[U]` int32 unit indices sorted by `moment` `[U]`, then `tie` `[U]`, then index: the
    permutation `jnp.lexsort((tie, moment))` gives, from `[U, U]` comparisons (no sort op)."""
    num = moment.shape[0]
    idx = jnp.arange(num)
    before = ((moment[None, :] < moment[:, None])
              | ((moment[None, :] == moment[:, None])
                 & ((tie[None, :] < tie[:, None])
                    | ((tie[None, :] == tie[:, None]) & (idx[None, :] < idx[:, None])))))
    rank = jnp.sum(before, axis=1)                                  # [U] place of unit i
    return jnp.sum(jnp.where(rank[None, :] == idx[:, None], idx[None, :], 0), axis=1
                   ).astype(jnp.int32)


def step_units(table: RaceTable, units: Units, actions: jax.Array, n: int, m: int,
               key: jax.Array, dt: float = U.STEP_SECONDS, sequential: bool = False
               ) -> Tuple[Units, jax.Array, jax.Array]:
    """Advance every unit by one env step (the order is in the module docstring).

    Args:
      table: the race's stat arrays.
      units: `[U]` units before the step.
      actions: `[U]` int32 action codes (allies' from the agents, enemies' from the AI).
      n, m: number of allies and enemies (static).
      key: PRNG key for the order of simultaneous shots.
      dt: game seconds per env step.
      sequential: the reference path: fire order by `jnp.lexsort` and shots resolved by
        `resolve_shots_sequential` (same results bit for bit as the default `fire_order` and
        `resolve_shots`, slower; for tests).
    Returns:
      (units after the step, fired `[U]` bool (attacked or healed), target `[U]` int32 (-1 for
      none)).
    """
    num = n + m
    idx = jnp.arange(num)
    side = side_of(n, m)
    t = units.utype
    alive = units.health > 0
    speed = jnp.asarray(table.speed)[t]
    radius = jnp.asarray(table.radius)[t]
    heals = jnp.asarray(table.is_healer)[t]
    self_burst = jnp.asarray(table.splash_on_self)[t]

    target, named = resolve_targets(table, t, actions, n, m)
    tt = t[target]
    valid_target = jnp.where(heals, jnp.asarray(table.healable)[tt],
                             jnp.asarray(table.can_hit)[t, tt])
    wants = alive & named & alive[target] & (target != idx) & valid_target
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

    # 2. attacks, in the order of their moments in the step
    dist = pairwise_distance(pos)
    in_reach = dist[idx, target] <= reach + REACH_TOLERANCE
    ready = units.cooldown < dt
    can_fire = wants & in_reach & ready & ~heals
    moment = jnp.where(can_fire, units.cooldown, jnp.inf)
    tie = jax.random.uniform(key, (num,))
    order = jnp.lexsort((tie, moment)) if sequential else fire_order(moment, tie)  # [U]

    enemy_of = side[:, None] != side[None, :]
    reaches = jnp.asarray(table.can_hit)[t[:, None], t[None, :]] & enemy_of   # [U, U]
    splash_r = jnp.asarray(table.splash_radius)[t]
    centre_dist = jnp.where(self_burst[:, None], dist, dist[target])
    splashed = (splash_r[:, None] > 0) & (centre_dist <= splash_r[:, None])
    struck = (idx[None, :] == target[:, None]) | splashed                      # [U, U]
    struck = struck & reaches
    raw = jnp.asarray(table.hit)[t[:, None], t[None, :]]                        # [U, U]
    hits = jnp.asarray(table.hits)[t]
    armor = jnp.asarray(table.armor)[t]
    has_banelings = bool(table.splash_on_self.any())
    # A death burst hits each enemy in its disc once (Banelings' race has no shields).
    burst_hits = (self_burst[:, None] & (dist <= splash_r[:, None]) & reaches)  # [U, U]
    burst_damage = jnp.where(burst_hits, jnp.asarray(table.damage)[t[:, None], t[None, :]], 0.0)

    shots = Shots(order=order.astype(jnp.int32), can_fire=can_fire, target=target,
                  struck=struck, raw=raw, hits=hits, armor=armor, self_burst=self_burst,
                  alive=alive, burst_damage=burst_damage)
    resolve = resolve_shots_sequential if sequential else resolve_shots
    health, shield, hit_by, fired = resolve(shots, units.health, units.shield, has_banelings)

    # 3. heals
    max_health = jnp.asarray(table.max_health)[t]
    heal = (wants & in_reach & heals & (units.energy >= U.MEDIVAC_HEAL_MIN_ENERGY)
            & (health > 0) & (health[target] > 0))
    earlier = heal[None, :] & (target[None, :] == target[:, None]) & (idx[None, :] < idx[:, None])
    heal = heal & ~jnp.any(earlier, axis=1)                                    # no stacking
    heal_amount = jnp.where(
        heal,
        jnp.minimum(jnp.minimum(jnp.asarray(table.heal_rate)[t] * dt,
                                units.energy * U.MEDIVAC_HP_PER_ENERGY),
                    max_health[target] - health[target]),
        0.0,
    )
    healed = jnp.zeros(num).at[target].add(heal_amount)
    health = jnp.where(health > 0, jnp.minimum(health + healed, max_health), 0.0)

    # 4. shields, energy, cooldowns
    since = jnp.where(hit_by, 0.0, units.since_damage + dt)
    regen = jnp.where(since >= U.SHIELD_REGEN_DELAY, U.SHIELD_REGEN_PER_SECOND * dt, 0.0)
    shield = jnp.minimum(shield + regen, jnp.asarray(table.max_shield)[t])
    shield = jnp.where(health > 0, shield, 0.0)
    energy = jnp.where(
        heals & (health > 0),
        jnp.clip(units.energy - heal_amount / U.MEDIVAC_HP_PER_ENERGY
                 + U.MEDIVAC_ENERGY_PER_SECOND * dt, 0.0, U.MEDIVAC_MAX_ENERGY),
        0.0,
    )
    max_cd = jnp.asarray(table.cooldown)[t]
    cooldown = jnp.where(fired, units.cooldown + max_cd - dt,
                         jnp.maximum(units.cooldown - dt, 0.0))
    new = Units(pos=pos, health=health, shield=shield, cooldown=cooldown, energy=energy,
                since_damage=since, utype=t)
    return new, fired | heal, jnp.where(wants, target, -1)
