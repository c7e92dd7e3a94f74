"""The combat grid: contract, masks, bounds, mechanics, sampling and the built-in AI.

Two compiled rollouts are shared by the module: terran_10_vs_11 (medivacs, the extra enemy,
both start layouts), half the envs' allies played by the built-in AI, half by random valid
actions, and protoss_5_vs_5 with mirrored (reflect)
starts, where some envs play the built-in AI against the AI and the rest play random actions.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.combat import engine as E
from envs.combat import features as F
from envs.combat import units as U
from envs.core import UnknownNameError

T_STEPS = 100           # >= one full episode per env (AI battles end within ~90 steps)
B_SMALL = 8
B_AI = 384              # AI vs AI episodes (mirrored starts)
B_RANDOM = 128          # random team vs AI episodes


def random_valid(key, avail):
    """`[..., A]` bool -> uniform available action `[...]`."""
    cdf = jnp.cumsum(avail, axis=-1)
    u = jax.random.uniform(key, avail.shape[:-1]) * cdf[..., -1]
    return jnp.sum(cdf <= u[..., None], axis=-1).astype(jnp.int32)


def make_rollout(env, num_envs, num_ai):
    """jit `rollout(key)`: first `num_ai` envs' allies play the built-in AI, the rest random."""
    use_ai = jnp.arange(num_envs) < num_ai

    def rollout(key):
        key_reset, key_steps = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(key_reset, num_envs))

        def body(state, key_step):
            heuristic = jax.vmap(env.heuristic_actions)(state)
            actions = jnp.where(use_ai[:, None], heuristic,
                                random_valid(key_step, state.avail_actions))
            nxt = jax.vmap(env.step)(state, actions)
            before = state.internal.units
            record = {
                "obs": state.obs, "avail": state.avail_actions, "actions": actions,
                "alive_before": before.health > 0,
                "pos_before": before.pos, "utype_before": before.utype,
                "health": nxt.internal.units.health, "shield": nxt.internal.units.shield,
                "utype": nxt.internal.units.utype,
                "pos_after": nxt.internal.units.pos,
                "applied": nxt.internal.last_actions, "fired": nxt.internal.fired,
                "target": nxt.internal.target,
                "reward": nxt.reward, "done": nxt.done, "terminated": nxt.terminated,
                "truncated": nxt.truncated, "won": nxt.metrics["won"],
                "lost": nxt.metrics["lost"], "features": nxt.features,
                "final_obs": nxt.final_obs, "gs": nxt.global_state,
                "episode_return": nxt.metrics["episode_return"],
                "length": nxt.metrics["episode_length"],
            }
            return nxt, record

        return jax.lax.scan(body, state, jax.random.split(key_steps, T_STEPS))[1]

    compiled = jax.jit(rollout)
    return lambda key: jax.tree_util.tree_map(np.asarray, compiled(key))


@pytest.fixture(scope="module")
def terran():
    env = envs.make("terran_10_vs_11")
    run = make_rollout(env, B_SMALL, B_SMALL // 2)
    return env, run, run(jax.random.PRNGKey(0))


@pytest.fixture(scope="module")
def protoss():
    env = envs.make("protoss_5_vs_5", p_reflect=1.0)
    return env, make_rollout(env, B_AI + B_RANDOM, B_AI)(jax.random.PRNGKey(1))


def first_episode(rec):
    """Per env: (won, lost) of the first episode in the rollout."""
    done = rec["done"]
    assert done.any(axis=0).all(), "every env must finish an episode within the rollout"
    first = np.argmax(done, axis=0)
    cols = np.arange(done.shape[1])
    return rec["won"][first, cols], rec["lost"][first, cols]


def test_names_and_contract_attributes():
    assert set(envs.combat.NAMES) == {n for n in envs.names() if "_vs_" in n}
    for name, (n, m) in [("protoss_5_vs_5", (5, 5)), ("zerg_10_vs_11", (10, 11))]:
        env = envs.make(name)
        assert (env.num_agents, env.num_allies, env.num_enemies) == (n, n, m) and env.discrete
        assert env.num_actions == 6 + max(n, m) and env.action_size == 1
        assert env.action_sizes == (env.num_actions,) * n
        assert env.obs_sizes == (env.obs_size,) * n
        assert env.unit_type_names == F.RACE_UNITS[env.race]
        assert env.num_features == len(env.feature_names) == 3 * (n + m) + 5
        assert env.episode_length == 200 and env.timeout_reward == 0.0
    with pytest.raises(UnknownNameError, match="protoss_5_vs_5"):
        envs.combat.make("protoss_3_vs_3")
    with pytest.raises(ValueError):
        envs.make("zerg_5_vs_5", reward="shaped")
    with pytest.raises(ValueError, match="timeout_reward"):
        envs.make("zerg_5_vs_5", timeout_reward=1.0)


def test_shapes_and_masks(terran):
    env, _, rec = terran
    n, m, T = env.num_allies, env.num_enemies, T_STEPS
    assert rec["obs"].shape == (T, B_SMALL, n, env.obs_size)
    assert rec["final_obs"].shape == (T, B_SMALL, n, env.obs_size)
    assert rec["gs"].shape == (T, B_SMALL, env.state_size)
    assert rec["features"].shape == (T, B_SMALL, env.num_features)
    avail, alive = rec["avail"], rec["alive_before"][..., :n]
    # Dead agents may only no-op; living ones never no-op and may always stop.
    assert (avail[..., 0] == ~alive).all()
    assert avail[..., 1][alive].all() and not avail[..., 1:][~alive].any()
    # Attacks only on living enemies within the shoot range; heals only on living friends.
    pos = rec["pos_before"]
    d_enemy = np.linalg.norm(pos[..., :n, None, :] - pos[..., None, n:, :], axis=-1)
    utype = rec["utype_before"][..., :n]
    shoot = env.table.shoot_range[utype]
    healer = env.table.is_healer[utype]
    ok = rec["alive_before"][..., None, n:] & (d_enemy <= shoot[..., None] + 1e-4)
    attack = avail[..., 6:6 + m] & ~healer[..., None]
    assert not (attack & ~ok).any()
    assert attack.any(), "some attack must become available in a random rollout"
    heal = avail[..., 6:6 + n] & healer[..., None]
    heal_ok = rec["alive_before"][..., None, :n] & ~env.table.is_healer[utype][..., None, :]
    assert not (heal & ~heal_ok).any()
    # Random actions are drawn from the mask (the second half of the envs).
    taken = np.take_along_axis(avail, rec["actions"][..., None], axis=-1)[..., 0]
    assert taken[:, B_SMALL // 2:].all()


def test_health_and_shields_stay_in_bounds(terran, protoss):
    for env, rec in [(terran[0], terran[2]), (protoss[0], protoss[1])]:
        max_h = env.table.max_health[rec["utype"]]
        max_s = env.table.max_shield[rec["utype"]]
        assert (rec["health"] >= 0).all() and (rec["health"] <= max_h + 1e-4).all()
        assert (rec["shield"] >= 0).all() and (rec["shield"] <= max_s + 1e-4).all()
        f = F.unpack(rec["features"], env.num_allies, env.num_enemies)
        for key in ("ally_health", "ally_shield", "enemy_health", "enemy_shield"):
            assert (f[key] >= 0).all() and (f[key] <= 1 + 1e-6).all()


def test_dead_units_take_no_action_and_are_not_targets(terran, protoss):
    for rec in (terran[2], protoss[1]):
        live = ~rec["done"]                                  # internal not replaced by a reset
        dead = ~rec["alive_before"] & live[..., None]
        assert (rec["applied"][dead] == E.ACTION_NOOP).all()
        assert not rec["fired"][dead].any()
        moved = np.linalg.norm(rec["pos_after"] - rec["pos_before"], axis=-1) > 0
        assert not moved[dead].any()
        t, b, u = np.nonzero(rec["fired"] & live[..., None])
        assert len(t) > 0
        target = rec["target"][t, b, u]
        assert (target >= 0).all() and rec["alive_before"][t, b, target].all()


def test_deterministic_per_key(terran):
    _, run, rec = terran
    again = run(jax.random.PRNGKey(0))
    for key in ("obs", "actions", "health", "reward", "gs"):
        np.testing.assert_array_equal(rec[key], again[key])
    other = run(jax.random.PRNGKey(7))
    assert not np.array_equal(rec["obs"][0], other["obs"][0])


def test_sparse_reward_is_won_minus_lost_per_episode(terran, protoss):
    wins = 0
    for env, rec in ((terran[0], terran[2]), (protoss[0], protoss[1])):
        done, reward = rec["done"], rec["reward"]
        assert (reward[~done] == 0).all()
        # +1 won, -1 lost, 0 for a draw or a time-out (SMACv2).
        np.testing.assert_array_equal(reward[done], (rec["won"] - rec["lost"])[done])
        np.testing.assert_array_equal(reward[done], F.sparse_return(rec["features"][done]))
        assert not (rec["won"] * rec["lost"]).any()
        assert (reward[rec["truncated"]] == 0).all()
        # An episode ends by termination or by the limit, never both.
        assert not (rec["terminated"] & rec["truncated"]).any()
        assert (rec["length"][rec["truncated"]] == env.episode_length).all()
        # A win's dense SMAC return is the scaled maximum (all enemy hp, kills, win bonus: 20)
        # less what the surviving enemies (Medivacs) kept; regenerated shields add to it.
        won = done & (rec["won"] > 0)
        f = F.unpack(rec["features"][won], env.num_allies, env.num_enemies)
        et = f["enemy_type"].astype(int)
        full = env.table.max_health[et] + env.table.max_shield[et]
        survivors = np.sum(np.where(f["enemy_health"] > 0, full + 10.0, 0.0), axis=-1)
        total = np.sum(full, axis=-1) + 10.0 * env.num_enemies + 200.0
        wins += won.sum()
        assert (rec["episode_return"][won] >= 20.0 * (1 - survivors / total) - 1e-3).all()
    assert wins > 0


def test_features_at_episode_end(protoss):
    env, rec = protoss
    f = F.unpack(rec["features"], env.num_allies, env.num_enemies)
    done = rec["done"]
    np.testing.assert_array_equal(f["won"][done], rec["won"][done])
    np.testing.assert_array_equal(f["steps"][done], rec["length"][done])
    wins = done & (rec["won"] > 0)
    assert (f["enemy_deaths"][wins] == env.num_enemies).all()
    assert (f["enemy_health"][wins] == 0).all()


def test_extra_enemy_type_is_drawn_from_its_race():
    keys = jax.random.split(jax.random.PRNGKey(3), 4000)
    for race, extra_law in [("protoss", (0.45, 0.45, 0.1)), ("terran", (0.5, 0.5, 0.0))]:
        env = envs.make(f"{race}_10_vs_11")
        utype = np.asarray(jax.jit(jax.vmap(lambda k: env.reset(k).internal.units.utype))(keys))
        ally, enemy = utype[:, :10], utype[:, 10:]
        np.testing.assert_array_equal(enemy[:, :10], ally)             # mirrored
        freq = np.bincount(enemy[:, 10], minlength=3) / len(keys)
        # SMAX leaves the extra enemy at one fixed type; here it follows the race's weights
        # (redrawn when it is the race's exception type: no lone medivac). 4000 draws: sd < 0.008.
        np.testing.assert_allclose(freq, extra_law, atol=0.035)
        ally_freq = np.bincount(ally.reshape(-1), minlength=3) / ally.size
        np.testing.assert_allclose(ally_freq, (0.45, 0.45, 0.1), atol=0.02)


def test_ai_beats_random_and_is_even_with_itself(protoss):
    _, rec = protoss
    won, lost = first_episode(rec)
    ai_won, ai_lost = won[:B_AI], lost[:B_AI]
    rand_won, rand_lost = won[B_AI:], lost[B_AI:]
    # Random allies against the AI: the AI wins almost always.
    assert rand_lost.mean() >= 0.85 and rand_won.mean() <= 0.05
    # AI against AI on mirrored starts: most games are decided, and the split is even
    # (with ~300 decided games the share's sd is ~0.03: the band is about 3.5 sd wide each way).
    decided = ai_won + ai_lost
    assert decided.mean() >= 0.6
    share = ai_won.sum() / decided.sum()
    assert 0.4 <= share <= 0.6, share


def _engine_step(race, units, actions, n, m):
    table = U.race_table(race)
    return jax.jit(lambda u, a: E.step_units(table, u, a, n, m, jax.random.PRNGKey(0)))(
        units, jnp.asarray(actions))


def _units(race, types, pos, health=None, shield=None, cooldown=None, since=None):
    table = U.race_table(race)
    names = table.names
    t = np.array([names.index(x) for x in types], np.int32)
    k = len(types)
    return E.Units(
        pos=jnp.asarray(pos, jnp.float32),
        health=jnp.asarray(table.max_health[t] if health is None else health, jnp.float32),
        shield=jnp.asarray(table.max_shield[t] if shield is None else shield, jnp.float32),
        cooldown=jnp.zeros(k) if cooldown is None else jnp.asarray(cooldown, jnp.float32),
        energy=jnp.where(jnp.asarray(table.is_healer[t]), U.MEDIVAC_START_ENERGY, 0.0),
        since_damage=jnp.zeros(k) if since is None else jnp.asarray(since, jnp.float32),
        utype=jnp.asarray(t),
    )


def test_baneling_bursts_with_area_damage_and_dead_units_do_nothing():
    # allies: baneling, zergling; enemies: zergling (target), zergling 1.7 away, hydralisk far,
    # and a dead hydralisk ordered to attack.
    units = _units("zerg", ["baneling", "zergling", "zergling", "zergling", "hydralisk",
                            "hydralisk"],
                   [[10, 10], [10.2, 10], [10.8, 10], [11.7, 10], [16, 10], [11, 11]],
                   health=[30, 35, 35, 35, 90, 0])
    actions = [6, 1, 1, 1, 1, 6 + 1]
    new, fired, _ = _engine_step("zerg", units, actions, 2, 4)
    h = np.asarray(new.health)
    burst = U.hit_damage(U.UNITS["baneling"], U.UNITS["zergling"])
    assert burst == 35.0
    assert h[0] == 0                      # the baneling dies when it bursts
    assert h[1] == 35                     # no friendly fire
    assert h[2] == 0 and h[3] == 0        # target and the zergling in the 2.2 radius
    assert h[4] == 90                     # out of the radius
    assert h[5] == 0 and not bool(fired[5])


def test_shields_absorb_then_regenerate_and_medivac_heals():
    # stalker hits a zealot: 13 off the shield (armor does not apply to shields), health
    # untouched.
    units = _units("protoss", ["stalker", "zealot", "zealot"], [[10, 10], [15, 10], [25, 25]],
                   shield=[80, 50, 0], since=[0, 0, U.SHIELD_REGEN_DELAY])
    new, _, _ = _engine_step("protoss", units, [6, 1, 1], 1, 2)
    np.testing.assert_allclose(np.asarray(new.shield)[1], 50 - 13, rtol=1e-6)
    assert float(new.health[1]) == 100
    np.testing.assert_allclose(float(new.shield[2]), U.SHIELD_REGEN_PER_SECOND * U.STEP_SECONDS,
                               rtol=1e-5)
    # A medivac heals a hurt marine by heal_rate * dt and pays energy for it.
    units = _units("terran", ["medivac", "marine", "marine"], [[10, 10], [11, 10], [30, 30]],
                   health=[150, 20, 45])
    new, fired, target = _engine_step("terran", units, [7, 1, 1], 2, 1)
    gain = U.UNITS["medivac"].heal_rate * U.STEP_SECONDS
    np.testing.assert_allclose(float(new.health[1]), 20 + gain, rtol=1e-5)
    assert bool(fired[0]) and int(target[0]) == 1
    assert float(new.energy[0]) < U.MEDIVAC_START_ENERGY


@pytest.mark.parametrize("name,kwargs", [("terran_5_vs_5", {}), ("protoss_5_vs_5", {"reward": "dense"}),
                                         ("zerg_5_vs_5", {}), ("halfcheetah_2x3", {}),
                                         ("toy_continuous", {}), ("toy_discrete", {})])
def test_step_returns_the_types_reset_returns(name, kwargs):
    """dtype, shape and weak type of every EnvState leaf are the same after reset and after step,
    so a carried state (lax.scan, or a host loop feeding it back) never retraces (traced only)."""
    env = envs.make(name, **kwargs)
    s0 = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    action = (jax.ShapeDtypeStruct((env.num_agents,), jnp.int32) if env.discrete
              else jax.ShapeDtypeStruct((env.num_agents, env.action_size), jnp.float32))
    s1 = jax.eval_shape(env.step, s0, action)
    avals = lambda s: jax.tree_util.tree_map(lambda x: (x.dtype, x.shape, x.weak_type), s)  # noqa: E731
    assert jax.tree_util.tree_structure(s0) == jax.tree_util.tree_structure(s1)
    assert avals(s0) == avals(s1)
