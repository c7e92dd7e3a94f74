"""The combat grid's numbers: stat table, hand-built engine cases, scenario laws, observations.

Every engine case is 3 allies against 3 enemies (unused units dead, far away), so one compiled
`step_units` per race serves the whole module.
"""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.combat import engine as E
from envs.combat import enemy_ai
from envs.combat import scenarios as S
from envs.combat import units as U

N = M = 3
DT = U.STEP_SECONDS
FAR = [[31.0, 31.0]]

# Reference values and where they come from.
#   health, shield, armor, damage per hit, hits, bonus, cooldown, speed: Liquipedia unit pages,
#     StarCraft II Legacy of the Void, "Faster" game speed;
#   attack range (`unit_shoot_range` before `min_attack_range`), sight (`unit_sight_range`) and
#     shields (`unit_max_shield`): oxwhirl/smacv2 smacv2/env/starcraft2/starcraft2.py.
REFERENCE = {
    #            health shield armor dmg hits bonus  vs         cd     range sight speed
    "stalker":   (80, 80, 1, 13, 1, 5, "armored", 1.34, 6, 10, 4.13),
    "zealot":    (100, 50, 1, 8, 2, 0, "", 0.86, 0.1, 9, 3.15),
    "colossus":  (200, 150, 1, 10, 2, 5, "light", 1.07, 7, 10, 3.15),
    "marine":    (45, 0, 0, 6, 1, 0, "", 0.61, 5, 9, 3.15),
    "marauder":  (125, 0, 1, 10, 1, 10, "armored", 1.07, 6, 10, 3.15),
    "medivac":   (150, 0, 1, 0, 0, 0, "", 1.0, 4, 11, 3.5),
    "zergling":  (35, 0, 0, 5, 1, 0, "", 0.497, 0.1, 8, 4.13),
    "hydralisk": (90, 0, 0, 12, 1, 0, "", 0.59, 5, 9, 3.15),
    "baneling":  (30, 0, 0, 16, 1, 19, "light", 1.0, 0.25, 8, 3.5),
}
FIELDS = ("health", "shield", "armor", "damage", "hits", "bonus", "bonus_vs", "cooldown",
          "attack_range", "sight_range", "speed")


def test_unit_stats_match_the_reference():
    for name, ref in REFERENCE.items():
        got = tuple(getattr(U.UNITS[name], f) for f in FIELDS)
        assert got == ref, (name, got, ref)
    # Liquipedia: Medivac heal 12.6 hp/s, 1 energy per 3 hp, 5 energy to start, 50 of 200 at
    # spawn, +0.7875/s; Baneling burst radius 2.2; shields 2 per Normal second after 10 s.
    assert U.UNITS["medivac"].heal_rate == 12.6 and U.MEDIVAC_HP_PER_ENERGY == 3.0
    assert U.MEDIVAC_HEAL_MIN_ENERGY == 5.0 and U.MEDIVAC_START_ENERGY == 50.0
    assert U.MEDIVAC_ENERGY_PER_SECOND == 0.7875 and U.UNITS["baneling"].splash_radius == 2.2
    assert U.SHIELD_REGEN_PER_SECOND == pytest.approx(2.8)
    assert U.SHIELD_REGEN_DELAY == pytest.approx(7.142857, abs=1e-5)
    assert U.STEP_SECONDS == pytest.approx(8 / 22.4) and U.MIN_ATTACK_RANGE == 2.0
    # Damage of one attack on hull (armor applied), a few pairs worked by hand.
    hand = {("stalker", "stalker"): 17, ("zealot", "stalker"): 14, ("colossus", "zealot"): 28,
            ("marine", "marauder"): 5, ("marauder", "marauder"): 19, ("marine", "medivac"): 5,
            ("baneling", "zergling"): 35, ("baneling", "hydralisk"): 35,
            ("hydralisk", "baneling"): 12, ("marauder", "medivac"): 0, ("zealot", "colossus"): 14}
    for (a, b), dmg in hand.items():
        assert U.hit_damage(U.UNITS[a], U.UNITS[b]) == dmg, (a, b)
    terran = U.race_table("terran")
    # Ground-only weapons do not reach the Medivac (air); marines do; Medivacs never attack.
    np.testing.assert_array_equal(terran.can_hit, [[1, 1, 1], [1, 1, 0], [0, 0, 0]])
    assert U.race_table("zerg").can_hit.all() and U.race_table("protoss").can_hit.all()


def make_units(race, types, pos, health=None, shield=None, cooldown=None, since=None,
               energy=None):
    """Units `[6]` (3 allies, 3 enemies) from per-unit lists; None: full / ready / 0."""
    table = U.race_table(race)
    t = np.array([table.names.index(x) for x in types], np.int32)
    k = len(types)
    f = lambda x, default: jnp.asarray(default if x is None else x, jnp.float32)  # noqa: E731
    return E.Units(
        pos=f(pos, None), health=f(health, table.max_health[t]),
        shield=f(shield, table.max_shield[t]), cooldown=f(cooldown, np.zeros(k)),
        energy=f(energy, np.where(table.is_healer[t], U.MEDIVAC_START_ENERGY, 0.0)),
        since_damage=f(since, np.zeros(k)), utype=jnp.asarray(t))


@functools.lru_cache(maxsize=None)
def engine(race):
    """jit `(units, actions [6], key) -> (units, fired, target)` for 3 vs 3 of `race`."""
    table = U.race_table(race)
    return jax.jit(lambda u, a, k: E.step_units(table, u, a, N, M, k))


def step(race, units, actions, seed=0):
    return engine(race)(units, jnp.asarray(actions, jnp.int32), jax.random.PRNGKey(seed))


def attack(j):
    return E.NUM_NON_TARGET + j


STOP = E.ACTION_STOP


def test_colossus_splash_hits_enemies_near_the_target_only():
    # allies: colossus, zealot next to the target (no friendly fire), dead; enemies: zealot
    # target 7 away, zealot 0.9 from the target, zealot 1.5 from the target.
    pos = [[10, 10], [17.5, 10], FAR[0], [17, 10], [17, 10.9], [17, 11.5]]
    units = make_units("protoss", ["colossus", "zealot", "stalker"] + ["zealot"] * 3, pos,
                       health=[200, 100, 0, 100, 100, 100], shield=[150, 50, 0, 0, 0, 0])
    new, fired, _ = step("protoss", units, [attack(0), STOP, E.ACTION_NOOP, STOP, STOP, STOP])
    per_attack = U.hit_damage(U.UNITS["colossus"], U.UNITS["zealot"])          # 2 x (10+5-1)
    np.testing.assert_allclose(np.asarray(new.health), [200, 100, 0, 100 - per_attack,
                                                        100 - per_attack, 100])
    assert np.asarray(new.shield)[1] == 50 and bool(fired[0])


def test_armor_applies_to_hull_damage_only():
    # stalker -> zealot with 5 shields: 5 to the shield, (13 - 5) - 1 armor = 7 to health.
    # zealot -> stalker with 4 shields: hit 1: 4 shield, 4 - 1 = 3 health; hit 2: 8 - 1 = 7.
    pos = [[10, 10], [20, 20], FAR[0], [14, 10], [21.2, 20], [30, 5]]
    units = make_units("protoss", ["stalker", "zealot", "zealot", "zealot", "stalker", "stalker"],
                       pos, health=[80, 100, 0, 100, 80, 0], shield=[80, 50, 0, 5, 4, 0])
    new, _, _ = step("protoss", units, [attack(0), attack(1), E.ACTION_NOOP, STOP, STOP,
                                        E.ACTION_NOOP])
    h, s = np.asarray(new.health), np.asarray(new.shield)
    assert (h[3], s[3]) == (93, 0) and (h[4], s[4]) == (70, 0)
    # With shields to spare the whole hit goes to them, armor ignored: 13.
    units = units.replace(shield=jnp.asarray([80, 50, 0, 50, 80, 0], jnp.float32))
    new, _, _ = step("protoss", units, [attack(0), attack(1), E.ACTION_NOOP, STOP, STOP,
                                        E.ACTION_NOOP])
    assert float(new.shield[3]) == 37 and float(new.shield[4]) == 64 and float(new.health[4]) == 80


def test_shields_regenerate_at_2_8_per_second_after_the_delay():
    pos = [[2, 2], [2, 6], [2, 10], [30, 2], [30, 6], [30, 10]]
    units = make_units("protoss", ["stalker"] * 6, pos, shield=[0, 80, 80, 10, 80, 80],
                       since=[U.SHIELD_REGEN_DELAY - 1.5 * DT] + [0] * 2
                       + [U.SHIELD_REGEN_DELAY] + [0] * 2)
    shields = []
    for _ in range(4):
        units, _, _ = step("protoss", units, [STOP] * 6)
        shields.append(np.asarray(units.shield)[[0, 3]])
    shields = np.array(shields)
    # ally 0 waits one more step (0.5 dt short of the delay), then gains 2.8 * dt per step
    np.testing.assert_allclose(shields[:, 0], np.arange(4) * 2.8 * DT, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(shields[:, 1], 10 + np.arange(1, 5) * 2.8 * DT, rtol=1e-5)


def test_baneling_killed_before_bursting_still_bursts():
    # allies: hydralisk 4 from the enemy baneling, zergling 1 from it, dead; enemies: baneling
    # (5 health, ordered to stop), dead, dead. One hydralisk shot kills it; its burst kills the
    # zergling (35 damage) and misses the hydralisk.
    pos = [[10, 10], [13, 10], FAR[0], [14, 10], [30, 30], [30, 25]]
    units = make_units("zerg", ["hydralisk", "zergling", "zergling", "baneling", "zergling",
                                "zergling"], pos, health=[90, 35, 0, 5, 0, 0])
    new, fired, _ = step("zerg", units, [attack(0), STOP, E.ACTION_NOOP, STOP, E.ACTION_NOOP,
                                         E.ACTION_NOOP])
    np.testing.assert_array_equal(np.asarray(new.health), [90, 0, 0, 0, 0, 0])
    assert bool(fired[0]) and not bool(fired[3])
    # A baneling that bursts on attack dies and damages only once (no second burst on death).
    units = make_units("zerg", ["baneling", "zergling", "zergling", "hydralisk", "hydralisk",
                                "zergling"], [[10, 10], FAR[0], [30, 25], [10.8, 10], [11.5, 10],
                                              [30, 20]], health=[30, 0, 0, 90, 90, 0])
    new, _, _ = step("zerg", units, [attack(0), E.ACTION_NOOP, E.ACTION_NOOP, STOP, STOP,
                                     E.ACTION_NOOP])
    burst = U.hit_damage(U.UNITS["baneling"], U.UNITS["hydralisk"])           # 16 + 19 vs light
    np.testing.assert_array_equal(np.asarray(new.health), [0, 0, 0, 90 - burst, 90 - burst, 0])


def test_marauders_cannot_hit_medivacs():
    # allies: marauder and marine 3 from the enemy medivac; enemies: medivac, marauder, dead.
    pos = [[10, 10], [10, 12], FAR[0], [13, 10], [13, 12], [30, 20]]
    units = make_units("terran", ["marauder", "marine", "marine", "medivac", "marauder",
                                  "marine"], pos, health=[125, 45, 0, 150, 125, 0])
    new, fired, target = step("terran", units, [attack(0), STOP, E.ACTION_NOOP, STOP, STOP,
                                                E.ACTION_NOOP])
    assert float(new.health[3]) == 150 and not bool(fired[0]) and int(target[0]) == -1
    new, fired, _ = step("terran", units, [STOP, attack(0), E.ACTION_NOOP, STOP, STOP,
                                           E.ACTION_NOOP])
    assert float(new.health[3]) == 150 - 5 and bool(fired[1])
    # The action mask and the built-in AI agree: a marauder never targets the medivac.
    env = envs.make("terran_5_vs_5")
    big = make_units("terran", ["marauder", "marine"] + ["marine"] * 3 + ["medivac"] + ["marine"] * 4,
                     [[10, 10], [10, 12]] + FAR * 3 + [[13, 10]] + FAR * 4,
                     health=[125, 45, 0, 0, 0, 150, 0, 0, 0, 0])
    avail = np.asarray(env.avail_actions(big))
    assert not avail[0, attack(0)] and avail[1, attack(0)]
    ai = np.asarray(enemy_ai.ai_actions(env.table, big, jnp.zeros(10, jnp.int32), 5, 5, side=0))
    assert ai[0] != attack(0) and ai[1] == attack(0)


def test_medivac_heals_do_not_stack_and_need_5_energy():
    # allies: medivac, medivac, hurt marine; both heal the marine: it gains one heal.
    pos = [[10, 10], [10, 11], [11, 10], [30, 30], [30, 25], [30, 20]]
    units = make_units("terran", ["medivac", "medivac", "marine", "marine", "marine", "marine"],
                       pos, health=[150, 150, 20, 0, 0, 0])
    new, fired, _ = step("terran", units, [attack(2), attack(2), STOP] + [E.ACTION_NOOP] * 3)
    gain = 12.6 * DT
    np.testing.assert_allclose(float(new.health[2]), 20 + gain, rtol=1e-5)
    assert list(np.asarray(fired)[:2]) == [True, False]
    regen = U.MEDIVAC_ENERGY_PER_SECOND * DT
    np.testing.assert_allclose(np.asarray(new.energy)[:2], [50 - gain / 3 + regen, 50 + regen],
                               rtol=1e-5)
    # Below 5 energy a Medivac does not start healing, and its energy regenerates.
    units = units.replace(energy=jnp.asarray([4.9, 0, 0, 0, 0, 0], jnp.float32))
    new, fired, _ = step("terran", units, [attack(2), STOP, STOP] + [E.ACTION_NOOP] * 3)
    assert float(new.health[2]) == 20 and not bool(fired[0])
    np.testing.assert_allclose(float(new.energy[0]), 4.9 + regen, rtol=1e-5)


def test_damage_is_time_ordered_within_a_step():
    # A marine that dies earlier in the step does not fire. Two 5-health marines 4 apart:
    # each shot kills. Ally 0 ready at 0.1 s, enemy 0 at 0.2 s: the ally always wins.
    pos = [[10, 10], FAR[0], [30, 25], [14, 10], [30, 20], [30, 15]]
    units = make_units("terran", ["marine"] * 6, pos, health=[5, 0, 0, 5, 0, 0],
                       cooldown=[0.1, 0, 0, 0.2, 0, 0])
    acts = [attack(0), E.ACTION_NOOP, E.ACTION_NOOP, attack(0), E.ACTION_NOOP, E.ACTION_NOOP]
    for seed in range(3):
        new, fired, _ = step("terran", units, acts, seed)
        assert float(new.health[0]) == 5 and float(new.health[3]) == 0
        assert bool(fired[0]) and not bool(fired[3])
        assert float(new.cooldown[3]) == 0.0          # the weapon stays ready
    # Both ready at once: a random order per step, fair between the sides, never both dead.
    units = units.replace(cooldown=jnp.zeros(6))
    batch = jax.vmap(lambda k: engine("terran")(units, jnp.asarray(acts), k)[0].health)
    health = np.asarray(batch(jax.random.split(jax.random.PRNGKey(5), 400)))
    ally_won = health[:, 0] > 0
    assert np.all(ally_won != (health[:, 3] > 0))
    assert 0.42 <= ally_won.mean() <= 0.58          # sd 0.025 for 400 draws



def random_battles(race, key, battles, n, m):
    """`battles` random crowded states of `n` vs `m` `race` units (some dead, most badly hurt,
    shields often 0, cooldowns often 0 or inside the step) and random actions, mostly attacks:
    `(units, actions)` with a leading `[battles]` axis."""
    table = U.race_table(race)
    num = n + m
    k = jax.random.split(key, 8)
    t = jax.random.randint(k[0], (battles, num), 0, len(table.names))
    max_h, max_s = jnp.asarray(table.max_health)[t], jnp.asarray(table.max_shield)[t]
    health = jnp.ceil(max_h * jax.random.uniform(k[1], t.shape, minval=0.02, maxval=0.3))
    health = jnp.where(jax.random.uniform(k[2], t.shape) < 0.1, 0.0, health)
    cooldown = jnp.where(jax.random.uniform(k[3], t.shape) < 0.5, 0.0,
                         jax.random.uniform(k[4], t.shape, maxval=2 * DT))
    heals = jnp.asarray(table.is_healer)[t]
    units = E.Units(pos=10 + 6 * jax.random.uniform(k[5], (battles, num, 2)), health=health,
                    shield=max_s * jax.random.uniform(k[6], t.shape, minval=-1.0).clip(0.0),
                    cooldown=cooldown,
                    energy=jnp.where(heals, 20.0, 0.0), since_damage=jnp.full(t.shape, 8.0),
                    utype=t.astype(jnp.int32))
    actions = E.NUM_NON_TARGET + jax.random.randint(k[7], (battles, num), -1, max(n, m))
    return units, jnp.maximum(actions, E.ACTION_STOP).astype(jnp.int32)


@pytest.mark.parametrize("race", ["protoss", "terran", "zerg"])
def test_fast_shot_resolution_equals_the_sequential_reference(race):
    # resolve_shots stops after the last link that can change anything; resolve_shots_sequential
    # runs every link. Same units, fired and targets bit for bit on crowded random battles.
    table, n, m, battles = U.race_table(race), 5, 6, 512
    units, actions = random_battles(race, jax.random.PRNGKey(7), battles, n, m)
    keys = jax.random.split(jax.random.PRNGKey(8), battles)

    def both(u, a, key):
        return (E.step_units(table, u, a, n, m, key),
                E.step_units(table, u, a, n, m, key, sequential=True))

    fast, ref = jax.jit(jax.vmap(both))(units, actions, keys)
    for got, want in zip(jax.tree_util.tree_leaves(fast), jax.tree_util.tree_leaves(ref)):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    # fire_order is lexsort's permutation, ties in both keys included (then by index).
    rng = np.random.default_rng(0)
    moment = np.where(rng.random((64, 11)) < 0.3, np.inf, rng.integers(0, 3, (64, 11)) / 4)
    tie = rng.integers(0, 3, (64, 11)).astype(np.float32)
    np.testing.assert_array_equal(
        jax.vmap(E.fire_order)(jnp.asarray(moment, jnp.float32), jnp.asarray(tie)),
        np.lexsort((tie, moment)))
    # The battles exercise the order: units die, and some ready attackers die before firing.
    new, fired, target = ref
    fired, target = np.asarray(fired), np.asarray(target)
    alive = np.asarray(units.health) > 0
    died = alive & (np.asarray(new.health) == 0)
    ready = (np.asarray(units.cooldown) < DT) & (target >= 0)
    assert died.sum() > battles // 4
    assert (died & ready & ~fired).sum() > 10

# ------------------------------------------------------------------ scenario laws, env rules
RESETS = 2000


@pytest.fixture(scope="module")
def starts():
    """Types `[R, U]` and positions `[R, U, 2]` of RESETS resets of zerg_10_vs_11."""
    env = envs.make("zerg_10_vs_11")
    keys = jax.random.split(jax.random.PRNGKey(11), RESETS)
    units = jax.jit(jax.vmap(lambda k: env.reset(k).internal.units))(keys)
    return np.asarray(units.utype), np.asarray(units.pos), np.asarray(units.cooldown)


def test_unit_types_follow_the_race_weights_and_mirror(starts):
    utype, _, cooldown = starts
    ally, enemy = utype[:, :10], utype[:, 10:]
    np.testing.assert_array_equal(enemy[:, :10], ally)
    freq = np.bincount(ally.reshape(-1), minlength=3) / ally.size   # 20000 draws: sd < 0.004
    np.testing.assert_allclose(freq, (0.45, 0.45, 0.1), atol=0.015)
    # The extra enemy is its own group: never a lone baneling, zergling/hydralisk 50/50.
    extra = np.bincount(enemy[:, 10], minlength=3) / RESETS
    np.testing.assert_allclose(extra, (0.5, 0.5, 0.0), atol=0.04)
    assert (cooldown == 0).all()                    # weapons ready at the start


def test_no_team_of_banelings_only():
    # Teams of 2 drawn 4000 times: never two banelings; P(one) = 2 * .1 * .9 / (1 - .01).
    u = jax.random.uniform(jax.random.PRNGKey(2), (4000, S.team_uniforms(2)))
    table = U.race_table("zerg")
    teams = np.asarray(jax.vmap(lambda x: S.sample_team(x, table.weights, table.exception, 2))(u))
    banelings = (teams == 2).sum(axis=1)
    assert not (banelings == 2).any()
    assert abs((banelings == 1).mean() - 0.18 / 0.99) < 0.03        # sd 0.006


def test_start_geometry_reflect_or_surrounded_with_p_half(starts):
    _, pos, _ = starts
    ally, enemy = pos[:, :10], pos[:, 10:]
    jitter = S.SPAWN_JITTER + 1e-4
    surrounded = np.all(np.abs(ally - 16.0) <= jitter, axis=(1, 2))
    reflect = ~surrounded
    assert abs(surrounded.mean() - 0.5) < 0.04                   # sd 0.011
    # reflect: allies in x [0, 15] (jittered), mirrored enemies, the extra one on the right
    a, e = ally[reflect], enemy[reflect]
    assert a[..., 0].min() >= 0 and a[..., 0].max() <= 15 + jitter
    assert np.all(np.abs(e[:, :10, 0] + a[..., 0] - 32) <= 2 * jitter)
    assert np.all(np.abs(e[:, :10, 1] - a[..., 1]) <= 2 * jitter)
    assert e[:, 10, 0].min() >= 16 - jitter
    assert abs(a[..., 0].mean() - 7.5) < 0.3 and abs(a[..., 1].mean() - 16) < 0.5
    # surrounded: enemies on the diagonals, at least 2 * sqrt(2) from the centre (less jitter),
    # in 1-4 groups
    e = enemy[surrounded]
    on_diagonal = (np.abs(e[..., 0] - e[..., 1]) <= 2 * jitter) | (
        np.abs(e[..., 0] + e[..., 1] - 32) <= 2 * jitter)
    assert on_diagonal.all()
    assert (np.linalg.norm(e - 16.0, axis=-1) >= 2 * np.sqrt(2) - np.sqrt(2) * jitter).all()
    quadrant = (e[..., 0] > 16).astype(int) * 2 + (e[..., 1] > 16)
    groups = np.array([len(np.unique(q)) for q in quadrant])
    assert set(np.unique(groups)) == {1, 2, 3, 4}


def test_outcomes_draws_and_time_outs():
    env = envs.make("zerg_5_vs_5", episode_length=1, timeout_reward=-1.0)
    state = env.reset(jax.random.PRNGKey(0))
    step_fn = jax.jit(env.step)
    # A time-out scores timeout_reward (-1 here; SMACv2's 0 by default).
    out = step_fn(state, jnp.full(5, STOP))
    assert bool(out.truncated) and float(out.reward) == -1.0
    # Allied baneling bursts on the last enemy zergling, killing itself: a draw, reward 0.
    types = ["baneling"] + ["zergling"] * 4 + ["zergling"] * 5
    units = make_units("zerg", types, [[10, 10]] + FAR * 4 + [[10.5, 10]] + FAR * 4,
                       health=[30, 0, 0, 0, 0, 35, 0, 0, 0, 0])
    out = step_fn(state.replace(internal=state.internal.replace(units=units)),
                  jnp.asarray([attack(0)] + [E.ACTION_NOOP] * 4))
    assert bool(out.terminated) and float(out.reward) == 0.0
    assert float(out.metrics["draw"]) == 1 and float(out.metrics["lost"]) == 0
    # Both sides wiped out: a draw for protoss/zerg, a loss for terran (SMACv2's order).
    for race, lost in (("protoss", False), ("terran", True)):
        e = envs.make(f"{race}_5_vs_5")
        dead = make_units(race, [e.unit_type_names[0]] * 10, FAR * 10, health=np.zeros(10))
        won, is_lost, term = e.outcome(dead)
        assert (bool(won), bool(is_lost), bool(term)) == (False, lost, True)


def test_observation_contents_on_a_hand_built_state():
    env = envs.make("protoss_5_vs_5")
    # allies: stalker (10, 10), zealot (12, 10) at half health and shields, 3 dead; enemies:
    # stalker (14, 13) 5 away (in shoot range 6), colossus (25, 25) beyond sight, 3 dead.
    pos = [[10, 10], [12, 10]] + FAR * 3 + [[14, 13], [25, 25]] + FAR * 3
    types = ["stalker", "zealot"] + ["stalker"] * 3 + ["stalker", "colossus"] + ["stalker"] * 3
    health = [80, 50, 0, 0, 0, 80, 200, 0, 0, 0]
    shield = [80, 25, 0, 0, 0, 80, 150, 0, 0, 0]
    units = make_units("protoss", types, pos, health=health, shield=shield,
                       cooldown=[0.67] + [0] * 9)
    avail = env.avail_actions(units)
    obs = np.asarray(env.observe(units, avail))[0]
    k = env.unit_feature_size                       # 4 + 2 + 3
    moves, rest = obs[:4], obs[4:]
    enemies, rest = rest[:5 * k].reshape(5, k), rest[5 * k:]
    allies, rest = rest[:4 * k].reshape(4, k), rest[4 * k:]
    own, agent_id = rest[:7], rest[7:]
    np.testing.assert_array_equal(moves, [1, 1, 1, 1])
    np.testing.assert_allclose(enemies[0], [1, 0.5, 0.4, 0.3, 1, 1, 1, 0, 0], rtol=1e-6)
    assert not enemies[1:].any()                    # beyond sight (15.6 > 10) or dead
    np.testing.assert_allclose(allies[0], [1, 0.2, 0.2, 0, 0.5, 0.5, 0, 1, 0], rtol=1e-6)
    assert not allies[1:].any()
    np.testing.assert_allclose(own, [1, 1, 10 / 32, 10 / 32, 1, 0, 0], rtol=1e-6)
    np.testing.assert_array_equal(agent_id, [1, 0, 0, 0, 0])
    # The zealot (melee, shoot range 2) sees the stalker 3.6 away but cannot attack it.
    zealot = np.asarray(env.observe(units, avail))[1]
    assert zealot[4] == 0 and zealot[5] == pytest.approx(np.hypot(2, 3) / 9, rel=1e-6)
    # Global state: ally 0 = health, cooldown fraction, x, y relative to the centre, shield, type.
    internal = env.reset(jax.random.PRNGKey(0)).internal.replace(units=units)
    gs = np.asarray(env.global_state(internal))
    np.testing.assert_allclose(gs[:8], [1, 0.5, -6 / 32, -6 / 32, 1, 1, 0, 0], rtol=1e-5)
