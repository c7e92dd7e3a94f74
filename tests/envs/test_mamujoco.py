"""Contract tests of the MJX MaMuJoCo envs (envs/mamujoco): shapes, rewards, resets, bad input.

Compiled rollouts are shared through module-scoped fixtures; episodes are shortened with
`episode_length` so that auto-resets happen inside a few steps.
"""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import mamujoco
from envs.core import UnknownNameError
from fast_compile import compile_fast

BATCH = 4
STEPS = 14
SHORT_EPISODE = 6


def rollout_fn(env):
    """jit((states [B], actions [T, B, N, A]) -> stacked states `[T, B, ...]`)."""

    def run(state, actions):
        def body(state, a):
            state = jax.vmap(env.step)(state, a)
            return state, state

        return jax.lax.scan(body, state, actions)[1]

    compiled = {}

    def call(state, actions):
        if "run" not in compiled:
            compiled["run"] = compile_fast(run, state, actions)
        return compiled["run"](state, actions)

    return call


def random_actions(env, seed, scale=1.0, steps=STEPS, batch=BATCH):
    rng = np.random.default_rng(seed)
    shape = (steps, batch, env.num_agents, env.action_size)
    return jnp.asarray(rng.uniform(-scale, scale, shape), jnp.float32)


@functools.lru_cache(maxsize=None)
def _batched_reset(env):
    return jax.jit(jax.vmap(env.reset))


def start_states(env, seed):
    return _batched_reset(env)(jax.random.split(jax.random.PRNGKey(seed), BATCH))


@pytest.fixture(scope="module")
def cheetah():
    env = mamujoco.make("halfcheetah_2x3", episode_length=SHORT_EPISODE)
    return env, rollout_fn(env)


@pytest.fixture(scope="module")
def cheetah_rollout(cheetah):
    env, run = cheetah
    return jax.device_get(run(start_states(env, 0), random_actions(env, 0)))


@pytest.mark.parametrize("name", mamujoco.NAMES)
def test_shapes_of_every_task(name):
    env = envs.make(name)
    state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    actions = jax.ShapeDtypeStruct((env.num_agents, env.action_size), jnp.float32)
    nxt = jax.eval_shape(env.step, state, actions)
    n = env.num_agents
    assert env.obs_size == max(env.obs_sizes) + n
    assert len(env.obs_sizes) == len(env.action_sizes) == n
    assert sum(env.action_sizes) == env.model.nu
    for s in (state, nxt):
        assert s.obs.shape == s.final_obs.shape == (n, env.obs_size)
        assert s.global_state.shape == s.final_global_state.shape == (env.state_size,)
        assert s.reward.shape == s.terminated.shape == s.truncated.shape == ()
        assert s.avail_actions.shape == (n, env.action_size)
        assert s.features.shape == (env.num_features,) == (len(env.feature_names),)
        assert s.obs.dtype == jnp.float32 and s.terminated.dtype == jnp.bool_
    assert not env.discrete and env.num_actions == env.action_size


def test_sizes_match_mamujoco_table():
    """REFERENCE.md section 3, read off the real mamujoco_v1."""
    expected = {
        "halfcheetah_2x3": ((12, 12), 17, (3, 3)),
        "halfcheetah_6x1": ((9, 9, 8, 9, 9, 8), 17, (1,) * 6),
        "hopper_3x1": ((8, 9, 8), 11, (1, 1, 1)),
        "swimmer_2x1": ((6, 6), 8, (1, 1)),
        "reacher_2x1": ((7, 10), 10, (1, 1)),
        "walker2d_2x3": ((12, 12), 17, (3, 3)),
        "ant_2x4": ((63, 63), 105, (4, 4)),
        "ant_2x4d": ((63, 63), 105, (4, 4)),
        "ant_4x2": ((42, 42, 42, 42), 105, (2, 2, 2, 2)),
        "humanoid_9_8": ((242, 170), 348, (9, 8)),
        "humanoidstandup_9_8": ((242, 170), 348, (9, 8)),
    }
    for name, (obs_sizes, state_size, action_sizes) in expected.items():
        env = mamujoco.make(name)
        assert (env.obs_sizes, env.state_size, env.action_sizes) == expected[name], name
    assert mamujoco.make("reacher_2x1").episode_length == 50
    assert mamujoco.make("hopper_3x1").episode_length == 1000


def test_agent_obsk_changes_local_view():
    # k=0: own joints + root only; k=2 reaches two hops along the cheetah's chain
    assert mamujoco.make("halfcheetah_6x1", agent_obsk=0).obs_sizes == (7,) * 6
    assert mamujoco.make("halfcheetah_6x1", agent_obsk=2).obs_sizes == (11, 10, 9, 11, 10, 9)


def test_obs_padding_and_agent_id(cheetah_rollout):
    env = mamujoco.make("halfcheetah_6x1")
    state = env.reset(jax.random.PRNGKey(1))
    obs = np.asarray(state.obs)
    for i, size in enumerate(env.obs_sizes):
        np.testing.assert_array_equal(obs[i, size:max(env.obs_sizes)], 0.0)
        np.testing.assert_array_equal(obs[i, max(env.obs_sizes):], np.eye(env.num_agents)[i])
    # the 2x3 rollout's rows carry ids too, also after auto-resets
    ids = cheetah_rollout.obs[..., -2:]
    np.testing.assert_array_equal(ids, np.broadcast_to(np.eye(2), ids.shape))


def test_dense_reward_sums_to_episode_return_and_truncates_at_limit(cheetah_rollout):
    s = cheetah_rollout
    length = s.metrics["episode_length"]
    # a short-episode cheetah never terminates and truncates exactly at the limit
    assert not s.terminated.any()
    np.testing.assert_array_equal(s.truncated, length == SHORT_EPISODE)
    np.testing.assert_array_equal(length[:SHORT_EPISODE, 0], np.arange(1, SHORT_EPISODE + 1))
    np.testing.assert_array_equal(length[SHORT_EPISODE, 0], 1)  # restarts after the reset
    ret = np.cumsum(s.reward[:SHORT_EPISODE], axis=0)
    np.testing.assert_allclose(s.metrics["episode_return"][:SHORT_EPISODE], ret, rtol=1e-5,
                               atol=1e-5)
    np.testing.assert_allclose(s.features[SHORT_EPISODE - 1, :, 0],
                               s.metrics["episode_return"][SHORT_EPISODE - 1])
    np.testing.assert_array_equal(s.features[SHORT_EPISODE - 1, :, 1], SHORT_EPISODE)


def test_auto_reset_keeps_final_obs(cheetah_rollout):
    s = cheetah_rollout
    done = s.terminated | s.truncated
    assert done.any() and not done.all()
    same = np.all(s.obs == s.final_obs, axis=(-1, -2))
    np.testing.assert_array_equal(same, ~done)
    np.testing.assert_array_equal(np.all(s.global_state == s.final_global_state, axis=-1), ~done)
    # after a reset the physics restarts near the initial pose (HalfCheetah noise +-0.1)
    t = SHORT_EPISODE - 1
    assert np.abs(s.global_state[t, :, :8] - 0.0).max() < 0.1 + 1e-6  # qpos[1:], qpos0 = 0
    assert np.isfinite(s.obs).all() and np.isfinite(s.final_obs).all()


def test_sparse_reward_pays_the_dense_return_at_the_end(cheetah, cheetah_rollout):
    env = mamujoco.make("halfcheetah_2x3", episode_length=SHORT_EPISODE, reward="sparse")
    s = jax.device_get(rollout_fn(env)(start_states(env, 0), random_actions(env, 0)))
    dense = cheetah_rollout
    done = s.terminated | s.truncated
    np.testing.assert_array_equal(done, dense.terminated | dense.truncated)
    np.testing.assert_array_equal(s.reward[~done], 0.0)
    np.testing.assert_allclose(s.reward[done], dense.metrics["episode_return"][done], rtol=1e-6)
    t = SHORT_EPISODE - 1
    np.testing.assert_allclose(s.reward[t], dense.reward[: t + 1].sum(0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(s.metrics["episode_return"], dense.metrics["episode_return"])


def test_actions_are_clipped_and_routed(cheetah):
    env, run = cheetah
    a = jnp.arange(6, dtype=jnp.float32).reshape(2, 3) / 10 - 0.25
    np.testing.assert_allclose(env.actions_to_ctrl(a), np.clip(np.asarray(a).reshape(-1), -1, 1))
    np.testing.assert_array_equal(env.actions_to_ctrl(10 * jnp.ones((2, 3))), np.ones(6))
    state = start_states(env, 2)
    ones = jnp.sign(random_actions(env, 2))
    big, unit = run(state, 5.0 * ones), run(state, ones)
    np.testing.assert_array_equal(big.obs, unit.obs)
    np.testing.assert_array_equal(big.reward, unit.reward)
    # 6x1: agent i's single entry drives actuator i
    env6 = mamujoco.make("halfcheetah_6x1")
    np.testing.assert_allclose(env6.actions_to_ctrl(jnp.linspace(-1, 1, 6)[:, None]),
                               np.linspace(-1, 1, 6), rtol=1e-6)


def test_nan_physics_ends_the_episode_without_reaching_obs(cheetah):
    env, run = cheetah
    keys = jax.random.split(jax.random.PRNGKey(4), BATCH)
    qpos = jnp.zeros((BATCH, env.model.nq))
    qvel = jnp.zeros((BATCH, env.model.nv)).at[0].set(1e30)  # env 0 blows up
    s = jax.device_get(run(jax.vmap(env.reset_to)(keys, qpos, qvel), random_actions(env, 4)))
    nan = s.metrics["nan_reset"] > 0
    assert nan[0, 0] and not nan[:, 1:].any() and not nan[1:, 0].any()
    assert s.terminated[0, 0] and s.reward[0, 0] == 0.0
    for field in (s.obs, s.final_obs, s.global_state, s.final_global_state, s.reward, s.features):
        assert np.isfinite(field).all()
    assert s.metrics["episode_length"][1, 0] == 1  # the next step starts a fresh episode
    assert s.metrics["episode_return"][1, 0] == s.reward[1, 0]


def test_determinism_per_key(cheetah, cheetah_rollout):
    env, run = cheetah
    np.testing.assert_array_equal(start_states(env, 0).obs, start_states(env, 0).obs)
    assert not np.allclose(start_states(env, 1).obs, start_states(env, 0).obs)
    again = jax.device_get(run(start_states(env, 0), random_actions(env, 0)))
    np.testing.assert_array_equal(again.obs, cheetah_rollout.obs)
    np.testing.assert_array_equal(again.reward, cheetah_rollout.reward)
    # the auto-reset draws from the carried key: different episodes after a reset
    t = SHORT_EPISODE - 1
    assert not np.allclose(cheetah_rollout.obs[t, 0], cheetah_rollout.obs[t, 1])


def test_reset_to_sets_the_physical_state(cheetah):
    env, _ = cheetah
    qpos = jnp.linspace(-0.2, 0.2, env.model.nq)
    qvel = jnp.linspace(1.0, -1.0, env.model.nv)
    state = env.reset_to(jax.random.PRNGKey(0), qpos, qvel)
    np.testing.assert_allclose(state.global_state, np.concatenate([qpos[1:], qvel]), rtol=1e-6)
    # agent 0 (bthigh, bshin, bfoot): own joints sorted by label, then fthigh, then the root
    q, v = np.asarray(qpos), np.asarray(qvel)
    expect = [q[5], v[5], q[4], v[4], q[3], v[3], q[6], q[1], q[2], v[0], v[1], v[2]]
    np.testing.assert_allclose(state.obs[0, :12], expect, rtol=1e-6)


@pytest.mark.parametrize("bad", ["halfcheetah_3x2", "walker2d_3x2", "walker"])
def test_unknown_names_list_the_valid_ones(bad):
    with pytest.raises(UnknownNameError) as err:
        mamujoco.make(bad)
    assert "halfcheetah_2x3" in str(err.value) or "2x3" in str(err.value)
    with pytest.raises(UnknownNameError):
        envs.make(bad)


def test_unknown_options_fail():
    with pytest.raises(UnknownNameError, match="faithful"):
        mamujoco.make("hopper_3x1", physics="turbo")
    with pytest.raises(UnknownNameError, match="sparse"):
        mamujoco.make("hopper_3x1", reward="episodic")
    with pytest.raises(TypeError):
        mamujoco.make("hopper_3x1", frame_skip=2)


def test_aliases_and_registry():
    assert envs.make("halfcheetah").name == "halfcheetah_2x3"
    assert set(mamujoco.NAMES) == set(n for n in envs.names() if envs.family_of(n) == "envs.mamujoco")
    assert mamujoco.ALIASES == {"halfcheetah": "halfcheetah_2x3", "hopper": "hopper_3x1", "swimmer": "swimmer_2x1",
                                "reacher": "reacher_2x1", "walker2d": "walker2d_2x3", "ant": "ant_2x4",
                                "humanoid": "humanoid_9_8", "humanoidstandup": "humanoidstandup_9_8",
                                "humanoid_9|8": "humanoid_9_8", "humanoidstandup_9|8": "humanoidstandup_9_8"}
    assert all(envs.make(alias).name == name for alias, name in (("ant", "ant_2x4"), ("walker2d", "walker2d_2x3"),
                                                                 ("humanoid_9|8", "humanoid_9_8")))


def test_physics_auto_is_native_on_cpu_and_mjx_elsewhere():
    from envs.mamujoco.env import resolve_physics
    assert resolve_physics("auto", "cpu") == "native"
    assert resolve_physics("auto", "gpu") == resolve_physics("auto", "tpu") == "fast"
    assert resolve_physics("faithful", "gpu") == "faithful"
    env = mamujoco.make("swimmer_2x1")
    assert env.physics == resolve_physics("auto") and (env.native is not None) == (env.physics == "native")
    with pytest.raises(UnknownNameError, match="native"):
        resolve_physics("warp")


def test_f64_bits_widen_float32_exactly():
    from envs.mamujoco.native import f64_bits
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.standard_normal(200) * 10.0 ** rng.integers(-30, 30, 200),
                        [0.0, -0.0, 1.0, -2.5, np.inf, -np.inf, 3.4e38, 1.2e-38]]).astype(np.float32)
    got = np.asarray(jax.jit(f64_bits)(x)).reshape(-1).view(np.float64)
    np.testing.assert_array_equal(got.view(np.uint64), x.astype(np.float64).view(np.uint64))
    assert np.isnan(np.asarray(f64_bits(jnp.float32(np.nan))).view(np.float64)).all()


def test_native_steps_agree_under_any_vmap_nesting():
    """The callback flattens every batched axis into one engine call: seeds x envs nested
    vmap, a flat vmap and one env at a time give the same bits."""
    env = mamujoco.make("hopper_3x1", physics="native")
    keys = jax.random.split(jax.random.PRNGKey(3), 6)
    acts = jax.random.uniform(jax.random.PRNGKey(4), (6, env.num_agents, env.action_size),
                              minval=-1, maxval=1)
    step2 = jax.jit(lambda k, a: env.step(env.reset(k), a))
    flat = jax.device_get(jax.jit(jax.vmap(step2))(keys, acts))
    nested = jax.device_get(jax.jit(jax.vmap(jax.vmap(step2)))(keys.reshape(2, 3, -1),
                                                               acts.reshape(2, 3, *acts.shape[1:])))
    single = jax.device_get(step2(keys[4], acts[4]))
    np.testing.assert_array_equal(nested.internal.rows.reshape(flat.internal.rows.shape), flat.internal.rows)
    np.testing.assert_array_equal(nested.obs.reshape(flat.obs.shape), flat.obs)
    np.testing.assert_array_equal(single.internal.rows, flat.internal.rows[4])
    assert not np.array_equal(flat.internal.rows[0], flat.internal.rows[1])
