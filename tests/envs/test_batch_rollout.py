"""`envs.core.batch_rollout` and `uniform_actions`: the vmapped rollout the benchmarks and the
judges' agreement experiment step, on the toy tasks (toy_discrete masks moves past its walls)."""
from types import SimpleNamespace

import jax
import numpy as np
import pytest

import envs
from envs.core import ACTION_BOUND, batch_rollout, uniform_actions

E, T = 6, 20


@pytest.mark.parametrize("name", ["toy_discrete", "toy_continuous"])
def test_random_actions_are_allowed_and_records_stack_per_step(name):
    env = envs.make(name, episode_length=5)

    def act(states, key):
        return uniform_actions(env, states, key)

    def record(states):   # what was available before this step's actions, and the step's outcome
        return states.avail_actions, states.done, states.metrics["episode_length"]

    run = batch_rollout(env, E, T, act=act, record=record)
    acted = jax.jit(lambda key: jax.lax.scan(
        lambda s, k: (jax.vmap(env.step)(s, act(s, k)), (s.avail_actions, act(s, k))),
        jax.vmap(env.reset)(jax.random.split(jax.random.split(key)[0], E)),
        jax.random.split(jax.random.split(key)[1], T))[1])
    final, (avail, done, length) = jax.jit(run)(jax.random.PRNGKey(0))
    assert avail.shape[:2] == done.shape == length.shape == (T, E)
    assert jax.tree_util.tree_leaves(final)[0].shape[0] == E
    # one record per step, in order: each step adds one to the episode's length, which starts
    # again after an episode ended (auto-reset); 5-step episodes end by step 5 at the latest
    length, done = np.asarray(length), np.asarray(done)
    np.testing.assert_array_equal(length[0], 1)
    np.testing.assert_array_equal(length[1:], np.where(done[:-1], 0, length[:-1]) + 1)
    assert length.max() == 5 and done.any()
    seen_avail, actions = jax.device_get(acted(jax.random.PRNGKey(0)))
    if env.discrete:
        assert actions.shape == (T, E, env.num_agents)
        chosen = np.take_along_axis(seen_avail, actions[..., None], axis=-1)[..., 0]
        assert chosen.all() and len(np.unique(actions)) == env.num_actions
        # a mask with holes: only the allowed actions are drawn, each of them
        mask = np.array([[True, False, True], [False, True, False]] * 3).reshape(E, 1, 3)
        draws = jax.vmap(lambda k: uniform_actions(env, SimpleNamespace(avail_actions=mask), k))(
            jax.random.split(jax.random.PRNGKey(1), 64))
        assert np.take_along_axis(np.broadcast_to(mask, (64,) + mask.shape), np.asarray(draws)[..., None], -1).all()
        assert set(np.unique(np.asarray(draws)[:, 0])) == {0, 2} and set(np.unique(np.asarray(draws)[:, 1])) == {1}
    else:
        assert actions.shape == (T, E, env.num_agents, env.action_size)
        assert np.abs(actions).max() <= ACTION_BOUND and actions.std() > 0.4   # uniform on [-1, 1]: std 0.58
