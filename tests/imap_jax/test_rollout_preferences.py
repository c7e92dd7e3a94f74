"""The rollout's episode ring buffer against the raw trajectory; pair sampling (the rule judge:
tests/imap_jax/test_judges.py)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from imap_jax import networks, preferences
from imap_jax.rollout import gather_episodes, init_rollout_state, make_rollout, usable_episodes

T, E, EP_LEN, TAPE, CAPACITY = 40, 3, 8, 20, 5


@pytest.fixture(scope="module")
def rolled():
    env = envs.make("toy_continuous", reward="sparse", episode_length=EP_LEN)
    policy = networks.Policy(env, (8,), True, 0.5)
    params = policy.init(jax.random.PRNGKey(0))
    rs = init_rollout_state(env, jax.random.PRNGKey(1), E, TAPE, CAPACITY)
    rs, traj = jax.jit(make_rollout(env, policy, T))(params, rs, jax.random.PRNGKey(2))
    return env, rs, jax.device_get(traj)


def _episodes_in(traj):
    """(end step, env, start, length) of every episode finished in the trajectory, completion order."""
    out = []
    done = np.logical_or(traj.terminated, traj.truncated)
    start = np.zeros(E, int)
    for t in range(T):
        for e in range(E):
            if done[t, e]:
                out.append((t, e, start[e], t - start[e] + 1))
                start[e] = t + 1
    return out


def test_ring_buffer_holds_the_last_completed_episodes(rolled):
    env, rs, traj = rolled
    expected = _episodes_in(traj)[-CAPACITY:]
    got = {(int(e), int(s), int(l)) for e, s, l, f in zip(rs.index.env, rs.index.start, rs.index.length, rs.index.filled) if f}
    assert got == {(e, s, l) for _, e, s, l in expected}
    assert int(rs.counter) == T


def test_gathered_episodes_match_the_trajectory(rolled):
    env, rs, traj = rolled
    usable = np.asarray(usable_episodes(rs.index, rs.counter, TAPE))
    slots = np.flatnonzero(usable)
    assert slots.size >= 2  # with TAPE=20, episodes that started at step >= 20 are still usable
    assert all(int(rs.index.start[k]) >= T - TAPE for k in slots)
    assert not any(usable[k] for k in range(CAPACITY) if int(rs.index.start[k]) < T - TAPE)
    batch = jax.device_get(gather_episodes(rs.tape, rs.index, jnp.asarray(slots), EP_LEN))
    for j, k in enumerate(slots):
        e, s, length = int(rs.index.env[k]), int(rs.index.start[k]), int(rs.index.length[k])
        sl = slice(s, s + length)
        np.testing.assert_array_equal(batch.obs[j, :length], traj.obs[sl, e])
        np.testing.assert_array_equal(batch.next_obs[j, :length], traj.next_obs[sl, e])
        np.testing.assert_array_equal(batch.action[j, :length], traj.action[sl, e])
        np.testing.assert_array_equal(batch.terminated[j, :length], traj.terminated[sl, e])
        assert batch.mask[j].sum() == length and not batch.terminated[j, length:].any()
        # sparse env: the episode's summed reward is its dense return, paid at the last step
        np.testing.assert_allclose(batch.sparse_return[j], traj.reward[sl, e].sum(), rtol=1e-5)
        np.testing.assert_allclose(batch.sparse_return[j], traj.episode_return[s + length - 1, e], rtol=1e-5)
        np.testing.assert_allclose(rs.index.dense_return[k], traj.episode_return[s + length - 1, e], rtol=1e-5)


def test_sample_pairs_draws_distinct_usable_episodes(rolled):
    _, rs, _ = rolled
    sample = jax.jit(preferences.sample_pairs, static_argnums=(2, 4))
    pairs = sample(rs.index, rs.counter, TAPE, jax.random.PRNGKey(5), (4, 16))
    usable = np.asarray(usable_episodes(rs.index, rs.counter, TAPE))
    assert pairs.a.shape == (4, 16) and bool(pairs.usable.all())
    assert usable[np.asarray(pairs.a)].all() and usable[np.asarray(pairs.b)].all()
    assert (np.asarray(pairs.a) != np.asarray(pairs.b)).all()
    empty = rs.index._replace(filled=jnp.zeros_like(rs.index.filled))
    none = sample(empty, rs.counter, TAPE, jax.random.PRNGKey(5), (3,))
    assert not bool(none.usable.any())

