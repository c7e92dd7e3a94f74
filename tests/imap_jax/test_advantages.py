"""GAE against a plain loop; Proposition 4.2 (exact local delta holds, the paper's literal one does not)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from imap_jax import advantages
from imap_jax.config import parse_overrides
from imap_jax.reward_model import IPLRewardModel
from imap_jax.rollout import Transition

GAMMA, LAM = 0.9, 0.8
T, E = 9, 3


def _loop_gae(delta, end, gamma, lam):
    adv = np.zeros_like(delta)
    carry = np.zeros_like(delta[0])
    for t in reversed(range(delta.shape[0])):
        carry = delta[t] + gamma * lam * (1.0 - end[t]) * carry
        adv[t] = carry
    return adv


def _episode_flags(rng):
    terminated = np.zeros((T, E), bool)
    truncated = np.zeros((T, E), bool)
    terminated[2, 0] = terminated[6, 1] = True
    truncated[4, 0] = truncated[5, 2] = True
    return terminated, truncated


def test_gae_scan_matches_python_loop_with_terminations_and_truncations():
    rng = np.random.default_rng(0)
    reward, value, next_value = (rng.normal(size=(T, E)).astype(np.float32) for _ in range(3))
    terminated, truncated = _episode_flags(rng)
    end = terminated | truncated
    delta = reward + GAMMA * (1.0 - terminated) * next_value - value
    got = advantages.gae(jnp.asarray(delta), jnp.asarray(end), GAMMA, LAM)
    np.testing.assert_allclose(got, _loop_gae(delta, end.astype(np.float32), GAMMA, LAM), rtol=1e-5, atol=1e-5)
    # termination: no bootstrapping; truncation: bootstraps from next_value, then cuts the recursion
    got_delta = advantages.global_delta(jnp.asarray(reward), jnp.asarray(value), jnp.asarray(next_value),
                                        jnp.asarray(terminated), GAMMA)
    np.testing.assert_allclose(got_delta[2, 0], reward[2, 0] - value[2, 0], rtol=1e-6)
    np.testing.assert_allclose(got_delta[4, 0], reward[4, 0] + GAMMA * next_value[4, 0] - value[4, 0], rtol=1e-6)
    np.testing.assert_allclose(got[4, 0], got_delta[4, 0], rtol=1e-6)  # nothing flows back past the cut


def test_local_delta_hand_computed():
    r = jnp.array([[[1.0, 2.0]]])
    w = jnp.array([[[0.5, 2.0]]])
    v, v1 = jnp.array([[3.0]]), jnp.array([[5.0]])
    term = jnp.array([[False]])
    exact = advantages.local_delta(r, w, v, v1, term, 0.9, "exact")
    np.testing.assert_allclose(exact[0, 0], [1.0 + (4.5 - 3.0) / (2 * 0.5), 2.0 + (4.5 - 3.0) / (2 * 2.0)], rtol=1e-6)
    paper = advantages.local_delta(r, w, v, v1, term, 0.9, "paper")
    np.testing.assert_allclose(paper[0, 0], [1.0 + 0.9 / 0.5 * 2.0, 2.0 + 0.9 / 2.0 * 2.0], rtol=1e-6)
    with pytest.raises(ValueError):
        advantages.local_delta(r, w, v, v1, term, 0.9, "other")


@pytest.fixture(scope="module")
def random_rewards():
    """Implicit rewards from the real IPL model (random networks, random linear mixer) on random data."""
    env = envs.make("toy_continuous", num_agents=3)
    cfg = parse_overrides(["ENV=toy_continuous", f"GAMMA={GAMMA}", "RM_HIDDEN=8", "NUM_ENVS=3",
                           "ROLLOUT_LEN=9", "MINIBATCH_SIZE=27"])
    model = IPLRewardModel(env, cfg)
    state = model.init(jax.random.PRNGKey(1))
    mixer = {"params": {"u": jnp.array([0.3, -1.0, 1.5]), "bias": jnp.array(0.7)}}
    state = state._replace(params=state.params._replace(mixer=mixer))
    rng = np.random.default_rng(2)
    n, o = env.num_agents, env.obs_size
    terminated, truncated = _episode_flags(rng)
    traj = Transition(
        obs=jnp.asarray(rng.normal(size=(T, E, n, o)), jnp.float32),
        global_state=jnp.asarray(rng.normal(size=(T, E, env.state_size)), jnp.float32),
        avail=jnp.ones((T, E, n, 2), bool),
        action=jnp.asarray(rng.normal(size=(T, E, n, 2)), jnp.float32),
        log_prob=jnp.zeros((T, E, n)), reward=jnp.zeros((T, E)),
        terminated=jnp.asarray(terminated), truncated=jnp.asarray(truncated),
        next_obs=jnp.asarray(rng.normal(size=(T, E, n, o)), jnp.float32),
        next_global_state=jnp.asarray(rng.normal(size=(T, E, env.state_size)), jnp.float32),
        episode_return=jnp.zeros((T, E)), episode_length=jnp.zeros((T, E), jnp.int32),
    )
    rewards = jax.jit(model.rewards)(state, traj)
    value = jnp.asarray(rng.normal(size=(T, E)), jnp.float32)
    next_value = jnp.asarray(rng.normal(size=(T, E)), jnp.float32)
    return rewards, value, next_value, traj, mixer


def _gap(rewards, value, next_value, traj, mode):
    a_tot, a_loc, _ = advantages.dual_advantages(rewards, value, next_value, traj.terminated,
                                                 traj.truncated, GAMMA, LAM, mode)
    const = advantages.residual_gae(rewards.residual, traj.terminated, traj.truncated, GAMMA, LAM)
    return np.abs(np.asarray(a_tot - jnp.sum(rewards.weights * a_loc, -1) - const)), np.abs(np.asarray(a_tot))


def test_linear_mixer_decomposes_the_implicit_reward(random_rewards):
    rewards, _, _, traj, mixer = random_rewards
    w = jax.nn.softplus(mixer["params"]["u"]) + 0.01
    np.testing.assert_allclose(rewards.weights[0, 0], w, rtol=1e-5)
    # R = sum_i w_i r_i + w (1 - gamma (1 - d)): the paper's (1 - gamma) w, and w at terminal steps
    expected = 0.7 * (1.0 - GAMMA * (1.0 - np.asarray(traj.terminated, np.float32)))
    np.testing.assert_allclose(rewards.residual, expected, rtol=1e-4, atol=1e-5)


def test_prop_4_2_holds_exactly_for_the_exact_local_delta(random_rewards):
    gap, scale = _gap(*random_rewards[:4], "exact")
    assert gap.max() < 1e-4 * max(1.0, scale.max())


def test_prop_4_2_fails_for_the_papers_literal_local_delta(random_rewards):
    gap, scale = _gap(*random_rewards[:4], "paper")
    assert gap.max() > 0.1 * scale.mean()
