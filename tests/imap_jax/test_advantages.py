"""GAE against a plain loop; Proposition 4.2 (exact local delta holds, the paper's literal one does not)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from imap_jax import advantages, networks, ppo
from imap_jax.config import parse_overrides
from imap_jax.reward_model import IPLRewardModel, RewardModelSettings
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
    model = IPLRewardModel(env, RewardModelSettings.of(cfg), cfg.gamma, cfg.share_params)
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
    return rewards, value, next_value, traj, mixer, model, state


def _gap(rewards, value, next_value, traj, mode):
    a_tot, a_loc, _ = advantages.dual_advantages(rewards, value, next_value, traj.terminated,
                                                 traj.truncated, GAMMA, LAM, mode)
    const = advantages.residual_gae(rewards.residual, traj.terminated, traj.truncated, GAMMA, LAM)
    return np.abs(np.asarray(a_tot - jnp.sum(rewards.weights * a_loc, -1) - const)), np.abs(np.asarray(a_tot))


def test_linear_mixer_decomposes_the_implicit_reward(random_rewards):
    rewards, _, _, traj, mixer, *_ = random_rewards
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


def _independent_global_reward(model, state, traj):
    """R_t from Q_tot and V_tot of the networks (not from `model.rewards`): `[T, E]`."""
    p = state.params._replace(v=state.target.v)
    q_tot = networks.mix(model.mixer_weights(p.mixer, traj.global_state), model.local_q(p.q, traj.obs, traj.action))
    v_next = networks.mix(model.mixer_weights(p.mixer, traj.next_global_state), model.local_v(p.v, traj.next_obs))
    return q_tot - GAMMA * (1.0 - traj.terminated.astype(jnp.float32)) * v_next


def test_prop_4_2_check_catches_wrong_local_rewards(random_rewards):
    rewards, value, next_value, traj, _, model, state = random_rewards
    r_tot = jax.jit(lambda st, tr: _independent_global_reward(model, st, tr))(state, traj)
    np.testing.assert_allclose(rewards.global_reward, r_tot, rtol=1e-5, atol=1e-5)

    @jax.jit
    def max_gaps(rw):
        a_tot, a_loc, _ = advantages.dual_advantages(rw, value, next_value, traj.terminated, traj.truncated,
                                                     GAMMA, LAM, "exact")
        reward_gap, adv_gap = advantages.prop42_gaps(rw, a_tot, a_loc, traj.terminated, traj.truncated, GAMMA, LAM)
        return jnp.max(jnp.abs(reward_gap)), jnp.max(jnp.abs(adv_gap))

    def gaps(rw):
        return tuple(float(x) for x in max_gaps(rw))

    scale = float(jnp.max(jnp.abs(r_tot)))
    assert max(gaps(rewards)) < 1e-4 * max(1.0, scale)                  # the right r_i: both identities hold
    noise = 0.1 * jax.random.normal(jax.random.PRNGKey(5), rewards.local_reward.shape[:-1])
    wrong = rewards._replace(local_reward=rewards.local_reward.at[..., 0].add(noise))
    reward_gap, adv_gap = gaps(wrong)
    assert reward_gap > 0.02 and adv_gap > 0.02                          # a perturbed r_0 is caught
    # the old definition (c_t = R_t - sum_i w_i r_i) hid it: the gap is zero by construction
    hidden = wrong._replace(residual=r_tot - jnp.sum(wrong.weights * wrong.local_reward, -1))
    assert max(gaps(hidden)) < 1e-4 * max(1.0, scale)


def test_per_agent_advantage_norm_removes_the_mixer_scale_freedom(random_rewards):
    """w_0 -> c w_0 with q_0, v_0 -> q_0 / c, v_0 / c leaves Q_tot, V_tot and every loss unchanged;
    the exact local advantage A_0 scales by 1 / c. ADV_NORM=per_agent gives the actors the same
    advantages either way; the joint normalisation (the old behaviour) does not."""
    rewards, value, next_value, traj, *_ = random_rewards
    c = jnp.array([4.0, 1.0, 1.0])
    scaled = rewards._replace(weights=rewards.weights * c, local_reward=rewards.local_reward / c)
    np.testing.assert_allclose(jnp.sum(scaled.weights * scaled.local_reward, -1),
                               jnp.sum(rewards.weights * rewards.local_reward, -1), rtol=1e-5, atol=1e-6)

    @jax.jit
    def local_adv(rw):
        return advantages.dual_advantages(rw, value, next_value, traj.terminated, traj.truncated,
                                          GAMMA, LAM, "exact")[1]

    a, a_scaled = local_adv(rewards), local_adv(scaled)
    np.testing.assert_allclose(a_scaled, a / c, rtol=1e-4, atol=1e-6)
    per_agent = ppo.apply_advantage_norm(a, "per_agent")
    np.testing.assert_allclose(ppo.apply_advantage_norm(a_scaled, "per_agent"), per_agent, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(jnp.std(per_agent, axis=(0, 1)), 1.0, rtol=1e-4)
    joint, joint_scaled = ppo.apply_advantage_norm(a, "joint"), ppo.apply_advantage_norm(a_scaled, "joint")
    assert float(jnp.max(jnp.abs(joint - joint_scaled))) > 0.1
    np.testing.assert_array_equal(ppo.apply_advantage_norm(a, "joint"), ppo.normalize_advantages(a))
