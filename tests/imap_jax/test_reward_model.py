"""IPL losses against hand-computed values, the label convention, the Extreme-V minimiser, and
Theorem 3.2 on a small synthetic MDP with Bradley-Terry (Gumbel-noise) preferences."""
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax

import envs
from imap_jax.config import parse_overrides
from imap_jax.reward_model import (
    IPLRewardModel, RewardModelSettings, bt_loss, chi2_penalty, discounted_sum, extreme_v_loss,
)
from imap_jax.rollout import EpisodeBatch


def ipl_model(env, cfg) -> IPLRewardModel:
    """The reward model a Trainer builds from `cfg`: its section, GAMMA and SHARE_PARAMS."""
    return IPLRewardModel(env, RewardModelSettings.of(cfg), cfg.gamma, cfg.share_params)


def _log_sigmoid(x):
    return -np.log1p(np.exp(-x))


class LossesJittedAndNot(chex.TestCase):
    """The IPL losses against hand-computed values, traced under jit and run eagerly."""

    @chex.variants(with_jit=True, without_jit=True)
    def test_bt_loss_hand_computed_and_label_convention(self):
        loss = self.variant(bt_loss)
        logit = jnp.array([0.0, 2.0, -1.0])
        p = jnp.array([1.0, 0.5, 0.0])
        valid = jnp.array([True, True, False])
        expected = (np.log(2.0) - 0.5 * (_log_sigmoid(2.0) + _log_sigmoid(-2.0))) / 2
        np.testing.assert_allclose(loss(logit, p, valid), expected, rtol=1e-6)
        # p_a_better = 1 means the FIRST episode is preferred: a larger S(a) - S(b) lowers the loss
        ok = jnp.array([True])
        assert loss(jnp.array([3.0]), jnp.array([1.0]), ok) < loss(jnp.array([-3.0]), jnp.array([1.0]), ok)
        assert loss(jnp.array([3.0]), jnp.array([0.0]), ok) > np.log(2.0)

    @chex.variants(with_jit=True, without_jit=True)
    def test_discounted_sum_and_chi2_hand_computed(self):
        x = jnp.array([[1.0, 2.0, 3.0, 4.0]])
        mask = jnp.array([[True, True, True, False]])
        np.testing.assert_allclose(self.variant(discounted_sum, static_argnums=2)(x, mask, 0.5),
                                   [1.0 + 1.0 + 0.75], rtol=1e-6)
        np.testing.assert_allclose(self.variant(chi2_penalty, static_argnums=2)(x, mask, 0.5),
                                   0.5 * (1 + 4 + 9) / 3, rtol=1e-6)

    @chex.variants(with_jit=True, without_jit=True)
    def test_extreme_v_loss_hand_computed(self):
        loss = self.variant(extreme_v_loss, static_argnames=("beta", "clip"))
        q, v = jnp.array([1.0, 0.0]), jnp.zeros(2)
        got = loss(q, v, jnp.array([True, True]), beta=1.0, clip=7.0)
        np.testing.assert_allclose(got, (1.0 - 2.0 / np.e) / 2, rtol=1e-6)
        # the clip caps z = (q - v) / beta
        clipped = loss(jnp.array([100.0]), jnp.zeros(1), jnp.array([True]), beta=1.0, clip=2.0)
        np.testing.assert_allclose(clipped, 1.0 - 2.0 * np.exp(-2.0) - np.exp(-2.0), rtol=1e-5)

    def test_losses_reject_mismatched_shapes(self):
        with self.assertRaises(AssertionError):   # labels of 3 pairs against 2 logits
            bt_loss(jnp.zeros(2), jnp.zeros(3), jnp.ones(3, bool))
        with self.assertRaises(AssertionError):   # a step mask that does not cover the episode
            discounted_sum(jnp.zeros((2, 5)), jnp.ones((2, 4), bool), 0.9)


def test_extreme_v_minimiser_is_beta_logmeanexp():
    """Discrete toy: 3 states x 4 actions, every (s, a) once; V(s) -> beta log mean_a exp(Q/beta)."""
    beta = 0.5
    q = jnp.array([[0.0, 1.0, 2.0, -1.0], [0.5, 0.5, 0.5, 0.5], [-2.0, 0.0, 1.5, 1.0]])
    mask = jnp.ones(q.shape, bool)
    tx = optax.adam(0.05)

    def loss(v):
        return extreme_v_loss(q, jnp.broadcast_to(v[:, None], q.shape), mask, beta, clip=7.0)

    @jax.jit
    def fit(v):
        def step(carry, _):
            v, opt = carry
            g = jax.grad(loss)(v)
            up, opt = tx.update(g, opt)
            return (optax.apply_updates(v, up), opt), None
        (v, _), _ = jax.lax.scan(step, (v, tx.init(v)), None, length=3000)
        return v

    v = fit(jnp.zeros(3))
    expected = beta * (jax.scipy.special.logsumexp(q / beta, axis=1) - np.log(q.shape[1]))
    np.testing.assert_allclose(v, expected, atol=2e-3)


# -- Theorem 3.2 -----------------------------------------------------------------------------

S, A, H, GAMMA = 4, 3, 6, 0.95


def _synthetic_mdp(seed, num_traj):
    rng = np.random.default_rng(seed)
    true_r = rng.normal(size=(S, A))
    trans = rng.integers(0, S, size=(S, A))  # deterministic transitions
    states = np.zeros((num_traj, H), int)
    actions = rng.integers(0, A, size=(num_traj, H))
    states[:, 0] = rng.integers(0, S, size=num_traj)
    for t in range(1, H):
        states[:, t] = trans[states[:, t - 1], actions[:, t - 1]]
    next_states = trans[states, actions]
    disc = GAMMA ** np.arange(H)
    returns = (true_r[states, actions] * disc).sum(1)
    return states, actions, next_states, returns


@functools.partial(jax.jit, static_argnums=(5,))
def _fit_ipl(states, actions, next_states, pairs, labels, steps):
    """Tabular Q(s, a), V(s) maximising the BT likelihood of implicit returns (+ a small chi^2)."""
    tx = optax.adam(0.05)
    mask = jnp.ones(states.shape, bool)

    def implicit_returns(params):
        q, v = params
        r = q[states, actions] - GAMMA * v[next_states]
        return discounted_sum(r, mask, GAMMA), r

    def loss(params):
        ret, r = implicit_returns(params)
        logit = ret[pairs[:, 0]] - ret[pairs[:, 1]]
        return bt_loss(logit, labels, jnp.ones(labels.shape, bool)) + chi2_penalty(r, mask, 1e-4)

    def step(carry, _):
        params, opt = carry
        up, opt = tx.update(jax.grad(loss)(params), opt)
        return (optax.apply_updates(params, up), opt), None

    params = (jnp.zeros((S, A)), jnp.zeros(S))
    (params, _), _ = jax.lax.scan(step, (params, tx.init(params)), None, length=steps)
    return implicit_returns(params)[0]


def _recovered_correlation(num_pairs, seed=0, num_traj=40):
    states, actions, next_states, returns = _synthetic_mdp(seed, num_traj)
    rng = np.random.default_rng(seed + 1)
    pairs = rng.integers(0, num_traj, size=(num_pairs, 2))
    utility = returns[pairs] + rng.gumbel(size=pairs.shape)   # BT with tau = 1
    labels = (utility[:, 0] >= utility[:, 1]).astype(np.float32)
    rec = _fit_ipl(jnp.asarray(states), jnp.asarray(actions), jnp.asarray(next_states),
                   jnp.asarray(pairs), jnp.asarray(labels), 1500)
    return float(np.corrcoef(np.asarray(rec), returns)[0, 1])


def test_theorem_3_2_implicit_returns_match_true_returns_as_pairs_grow():
    few = _recovered_correlation(num_pairs=20)
    many = _recovered_correlation(num_pairs=4000)
    assert many > 0.95, many
    assert many > few, (few, many)


TOY_BASE = ["ENV=toy_continuous", "RM_HIDDEN=8", "NUM_ENVS=4", "ROLLOUT_LEN=16", "MINIBATCH_SIZE=32"]


def _toy_episodes(env, k, p_=3, length=5):
    """Random padded episodes `[3, 5, ...]` (lengths 5, 3, 4; one terminal step) for loss checks."""
    n = env.num_agents
    k1, k2, k3, k4 = jax.random.split(k, 4)
    mask = jnp.arange(length)[None, :] < jnp.array([[5], [3], [4]])
    return EpisodeBatch(
        obs=jax.random.normal(k1, (p_, length, n, env.obs_size)),
        action=jax.random.normal(k2, (p_, length, n, env.action_size)),
        next_obs=jax.random.normal(k3, (p_, length, n, env.obs_size)),
        global_state=jax.random.normal(k4, (p_, length, env.state_size)),
        next_global_state=jax.random.normal(k4, (p_, length, env.state_size)) + 1.0,
        terminated=jnp.zeros((p_, length), bool).at[1, 2].set(True), mask=mask,
        sparse_return=jnp.zeros((p_,)), features=jnp.zeros((p_, 1)))


def test_local_chi2_adds_coef_times_mean_squared_local_reward():
    """LOCAL_CHI2_COEF (an option, not in the paper) adds `c * mean_{t,i} r_{i,t}^2` to the Q-step
    loss over the valid pairs' steps, with `r_i = q_i - gamma (1 - term) v_i(o')` built by hand."""
    env = envs.make("toy_continuous")
    big = TOY_BASE + ["RM_OUT_SCALE=1"]   # O(1) local rewards, so the difference of losses is well conditioned
    plain = ipl_model(env, parse_overrides(big))
    local = ipl_model(env, parse_overrides(big + ["LOCAL_CHI2_COEF=0.3"]))
    state = plain.init(jax.random.PRNGKey(0))
    n = env.num_agents
    keys = jax.random.split(jax.random.PRNGKey(1), 6)
    ep_a, ep_b = _toy_episodes(env, keys[0]), _toy_episodes(env, keys[1])
    p_better, valid = jnp.array([1.0, 0.0, 0.5]), jnp.array([True, False, True])
    qm = (state.params.q, state.params.mixer)
    loss0, _ = plain.q_loss(qm, state.params.v, ep_a, ep_b, p_better, valid)
    loss1, _ = local.q_loss(qm, state.params.v, ep_a, ep_b, p_better, valid)
    squares, count = 0.0, 0
    for ep in (ep_a, ep_b):
        q = np.asarray(plain.local_q(state.params.q, ep.obs, ep.action))
        v_next = np.asarray(plain.local_v(state.params.v, ep.next_obs))
        r = q - plain.gamma * (1.0 - np.asarray(ep.terminated, np.float32))[..., None] * v_next
        keep = np.asarray(ep.mask) & np.asarray(valid)[:, None]
        squares += float(np.sum((r ** 2)[keep]))
        count += int(keep.sum()) * n
    np.testing.assert_allclose(float(loss1 - loss0), 0.3 * squares / count, rtol=1e-4)


def test_target_networks_polyak_and_the_v_they_feed():
    """RM_TAU < 1: after one (Q-step, V-step) every target leaf is `(1 - tau) old + tau new`, and
    the rewards PPO sees use the target v (the one the Q-step fitted R against). RM_TAU = 1 keeps
    the targets equal to the online networks (Algorithm 1 as written)."""
    env = envs.make("toy_continuous")
    tau = 0.1
    model = ipl_model(env, parse_overrides(TOY_BASE + [f"RM_TAU={tau}"]))
    plain = ipl_model(env, parse_overrides(TOY_BASE + ["RM_TAU=1"]))
    state = model.init(jax.random.PRNGKey(0))
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    ep_a, ep_b = _toy_episodes(env, keys[0]), _toy_episodes(env, keys[1])
    p_better, valid = jnp.array([1.0, 0.0, 0.5]), jnp.array([True, True, True])
    new, _ = jax.jit(model.update_step)(state, ep_a, ep_b, p_better, valid)
    for old_t, online, target in zip(jax.tree_util.tree_leaves(state.target), jax.tree_util.tree_leaves(new.params),
                                     jax.tree_util.tree_leaves(new.target)):
        np.testing.assert_allclose(target, (1 - tau) * old_t + tau * online, rtol=1e-5, atol=1e-7)
    assert not np.allclose(jax.tree_util.tree_leaves(new.params.v)[0], jax.tree_util.tree_leaves(new.target.v)[0])
    plain_new, _ = jax.jit(plain.update_step)(plain.init(jax.random.PRNGKey(0)), ep_a, ep_b, p_better, valid)
    for online, target in zip(jax.tree_util.tree_leaves(plain_new.params), jax.tree_util.tree_leaves(plain_new.target)):
        np.testing.assert_array_equal(online, target)
    # rewards read the target v: swapping the online v for anything leaves them unchanged
    from imap_jax.rollout import Transition
    t_, e_ = 4, 2
    k = jax.random.split(jax.random.PRNGKey(2), 4)
    traj = Transition(
        obs=jax.random.normal(k[0], (t_, e_, env.num_agents, env.obs_size)),
        global_state=jax.random.normal(k[1], (t_, e_, env.state_size)),
        avail=jnp.ones((t_, e_, env.num_agents, 1), bool),
        action=jax.random.normal(k[2], (t_, e_, env.num_agents, env.action_size)),
        log_prob=jnp.zeros((t_, e_, env.num_agents)), reward=jnp.zeros((t_, e_)),
        terminated=jnp.zeros((t_, e_), bool), truncated=jnp.zeros((t_, e_), bool),
        next_obs=jax.random.normal(k[3], (t_, e_, env.num_agents, env.obs_size)),
        next_global_state=jax.random.normal(k[1], (t_, e_, env.state_size)) + 1.0,
        episode_return=jnp.zeros((t_, e_)), episode_length=jnp.zeros((t_, e_), jnp.int32))
    swapped = new._replace(params=new.params._replace(v=state.params.v))
    np.testing.assert_array_equal(model.rewards(new, traj).global_reward, model.rewards(swapped, traj).global_reward)
    by_hand, *_ = model.implicit_rewards(new.params._replace(v=new.target.v), traj.obs, traj.action, traj.next_obs,
                                         traj.global_state, traj.next_global_state, traj.terminated)
    np.testing.assert_allclose(model.rewards(new, traj).global_reward, by_hand, rtol=1e-6)


def test_v_step_on_collected_transitions():
    """RM_V_DATA=rollout: the V-step is one Adam step of the Extreme-V loss on the given collected
    transitions (not on the pairs' episodes); the Q-step is unchanged. Bad RM_STEPS fail in the config."""
    import pytest

    from imap_jax.config import ConfigError

    env = envs.make("toy_continuous")
    model = ipl_model(env, parse_overrides(TOY_BASE + ["RM_V_DATA=rollout", "RM_TAU=1"]))
    state = model.init(jax.random.PRNGKey(0))
    keys = jax.random.split(jax.random.PRNGKey(3), 5)
    ep_a, ep_b = _toy_episodes(env, keys[0]), _toy_episodes(env, keys[1])
    p_better, valid = jnp.array([1.0, 0.0, 0.5]), jnp.array([True, True, True])
    m, n = 12, env.num_agents
    transitions = (jax.random.normal(keys[2], (m, n, env.obs_size)),
                   jax.random.normal(keys[3], (m, n, env.action_size)),
                   jax.random.normal(keys[4], (m, env.state_size)))
    on_d, _ = model.update_step(state, ep_a, ep_b, p_better, valid, transitions)
    on_pairs, _ = model.update_step(state, ep_a, ep_b, p_better, valid)
    for x, y in zip(jax.tree_util.tree_leaves(on_d.params.q), jax.tree_util.tree_leaves(on_pairs.params.q)):
        np.testing.assert_array_equal(x, y)                      # same Q-step
    grads = jax.grad(model.v_loss_on)(state.params.v, on_d.params.q, on_d.params.mixer, *transitions,
                                      jnp.ones((m,), bool))
    updates, _ = model.v_tx.update(grads, state.v_opt)
    by_hand = optax.apply_updates(state.params.v, updates)
    for x, y in zip(jax.tree_util.tree_leaves(on_d.params.v), jax.tree_util.tree_leaves(by_hand)):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-7)
    assert not np.allclose(jax.tree_util.tree_leaves(on_d.params.v)[0], jax.tree_util.tree_leaves(on_pairs.params.v)[0])
    with pytest.raises(ConfigError, match="RM_STEPS"):
        parse_overrides(TOY_BASE + ["RM_V_DATA=rollout", "RM_STEPS=65"])      # batch 4 x 16 = 64 steps


def test_pref_gamma_sets_the_discount_of_the_bt_logit():
    """PREF_GAMMA=1: the BT logit is the plain sum of R over each episode; by default it is
    sum_t GAMMA^t R_t (the paper's P_R). Checked on the Q-step's reported BT loss."""
    import pytest

    from imap_jax.config import ConfigError

    env = envs.make("toy_continuous")
    big = TOY_BASE + ["RM_OUT_SCALE=1", "GAMMA=0.8"]   # O(1) rewards and a strong discount
    paper = ipl_model(env, parse_overrides(big))
    plain = ipl_model(env, parse_overrides(big + ["PREF_GAMMA=1"]))
    state = paper.init(jax.random.PRNGKey(0))
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    ep_a, ep_b = _toy_episodes(env, keys[0]), _toy_episodes(env, keys[1])
    p_better, valid = jnp.array([1.0, 0.0, 0.3]), jnp.array([True, True, True])
    params = state.params

    @jax.jit
    def losses_and_rewards(params):
        qm = (params.q, params.mixer)
        out = [m.q_loss(qm, params.v, ep_a, ep_b, p_better, valid)[1]["rm/pref_loss"] for m in (paper, plain)]
        rewards = [paper.implicit_rewards(params, ep.obs, ep.action, ep.next_obs, ep.global_state,
                                          ep.next_global_state, ep.terminated)[0] for ep in (ep_a, ep_b)]
        return out, rewards

    (loss_paper, loss_plain), (r_a, r_b) = jax.device_get(losses_and_rewards(params))

    def sums(r, ep, gamma):
        return np.sum(np.where(np.asarray(ep.mask), r * gamma ** np.arange(r.shape[-1]), 0.0), axis=-1)

    for loss, gamma in ((loss_paper, 0.8), (loss_plain, 1.0)):
        expected = bt_loss(jnp.asarray(sums(r_a, ep_a, gamma) - sums(r_b, ep_b, gamma)), p_better, valid)
        np.testing.assert_allclose(loss, expected, rtol=1e-5)
    assert abs(float(loss_paper) - float(loss_plain)) > 1e-3
    with pytest.raises(ConfigError, match="PREF_GAMMA"):
        parse_overrides(TOY_BASE + ["PREF_GAMMA=1.5"])


# -- Theorem 3.2 with the project's reward model -----------------------------------------------

MDP_S, MDP_A, MDP_H, MDP_N = 5, 3, 6, 2


def _two_agent_mdp(seed, num_traj):
    """A 2-agent tabular MDP with a factored reward r(s, a) = r_1(s, a_1) + r_2(s, a_2), deterministic
    transitions, uniform random actions. Agents see the one-hot state and their id; episodes of H steps.
    `-> (EpisodeBatch [num_traj, H, ...], true discounted returns [num_traj])`."""
    rng = np.random.default_rng(seed)
    r_local = rng.normal(size=(MDP_N, MDP_S, MDP_A))
    trans = rng.integers(0, MDP_S, size=(MDP_S, MDP_A, MDP_A))
    s = np.zeros((num_traj, MDP_H + 1), int)
    a = rng.integers(0, MDP_A, size=(num_traj, MDP_H, MDP_N))
    s[:, 0] = rng.integers(0, MDP_S, size=num_traj)
    for t in range(MDP_H):
        s[:, t + 1] = trans[s[:, t], a[:, t, 0], a[:, t, 1]]
    reward = r_local[0][s[:, :-1], a[..., 0]] + r_local[1][s[:, :-1], a[..., 1]]
    returns = (reward * GAMMA ** np.arange(MDP_H)).sum(1)
    onehot = np.eye(MDP_S, dtype=np.float32)[s]                               # [P, H+1, S]
    ids = np.broadcast_to(np.eye(MDP_N, dtype=np.float32), (num_traj, MDP_H + 1, MDP_N, MDP_N))
    obs = np.concatenate([np.repeat(onehot[:, :, None], MDP_N, axis=2), ids], axis=-1)   # [P, H+1, N, S+N]
    batch = EpisodeBatch(
        obs=jnp.asarray(obs[:, :-1]), action=jnp.asarray(a, jnp.int32), next_obs=jnp.asarray(obs[:, 1:]),
        global_state=jnp.asarray(onehot[:, :-1]), next_global_state=jnp.asarray(onehot[:, 1:]),
        terminated=jnp.zeros((num_traj, MDP_H), bool), mask=jnp.ones((num_traj, MDP_H), bool),
        sparse_return=jnp.asarray(returns, jnp.float32), features=jnp.zeros((num_traj, 1)))
    return batch, returns


def test_theorem_3_2_with_the_ipl_reward_model():
    """Trains `IPLRewardModel.update_step` itself (local q_i / v_i, linear mixer, Extreme-V, target
    networks; the config defaults but GAMMA and a higher RM_LR) on rule-judge labels of random pairs;
    the implicit discounted returns of HELD-OUT episodes must then order pairs like the true ones
    and correlate with them. An untrained model (or a flipped label convention) fails."""
    from types import SimpleNamespace

    env = SimpleNamespace(num_agents=MDP_N, obs_size=MDP_S + MDP_N, num_actions=MDP_A, discrete=True,
                          action_size=1, state_size=MDP_S)
    cfg = parse_overrides(TOY_BASE + [f"GAMMA={GAMMA}", "RM_HIDDEN=32", "RM_LR=3e-3", "RM_V_DATA=pairs"])
    model = ipl_model(env, cfg)
    train, train_ret = _two_agent_mdp(0, 256)
    test, test_ret = _two_agent_mdp(0, 512)
    test = jax.tree_util.tree_map(lambda x: x[256:], test)      # same MDP, unseen episodes
    test_ret = test_ret[256:]
    steps, batch = 600, 32

    @jax.jit
    def fit(key):
        def step(state, k):
            ij = jax.random.randint(k, (2, batch), 0, 256)
            ep_a, ep_b = (jax.tree_util.tree_map(lambda x: x[idx], train) for idx in ij)
            p = (ep_a.sparse_return > ep_b.sparse_return).astype(jnp.float32)
            return model.update_step(state, ep_a, ep_b, p, jnp.ones((batch,), bool))

        state, metrics = jax.lax.scan(step, model.init(key), jax.random.split(key, steps))
        p = state.params._replace(v=state.target.v)
        r, *_ = model.implicit_rewards(p, test.obs, test.action, test.next_obs, test.global_state,
                                       test.next_global_state, test.terminated)
        return discounted_sum(r, test.mask, GAMMA), metrics["rm/pref_acc"]

    implicit, acc = fit(jax.random.PRNGKey(0))
    implicit = np.asarray(implicit)
    corr = np.corrcoef(implicit, test_ret)[0, 1]
    i, j = np.triu_indices(len(test_ret), 1)
    agree = np.mean(np.sign(implicit[i] - implicit[j]) == np.sign(test_ret[i] - test_ret[j]))
    print(f"corr {corr:.3f} pair agreement {agree:.3f} train acc {float(acc[-50:].mean()):.3f}")
    assert corr > 0.9, corr
    assert agree > 0.85, agree
