"""PPO pieces against hand-computed values, and Proposition 4.3 with jax.grad."""
import chex
import jax
import jax.numpy as jnp
import numpy as np

from imap_jax import networks, ppo


class LossesJittedAndNot(chex.TestCase):
    """The losses and the policies' distributions, traced under jit and run eagerly."""

    @chex.variants(with_jit=True, without_jit=True)
    def test_clipped_surrogate_hand_computed(self):
        logp_old = jnp.zeros(4)
        logp = jnp.log(jnp.array([1.5, 0.5, 1.1, 0.7]))
        adv = jnp.array([1.0, -1.0, 2.0, 1.0])
        surr, _ = self.variant(ppo.clipped_surrogate, static_argnums=3)(logp, logp_old, adv, 0.2)
        np.testing.assert_allclose(surr, [1.2, -0.8, 2.2, 0.7], rtol=1e-5)

    @chex.variants(with_jit=True, without_jit=True)
    def test_value_loss_hand_computed(self):
        loss = self.variant(ppo.value_loss, static_argnums=3)
        value, old, target = jnp.array([1.0, 0.0]), jnp.array([0.0, 0.0]), jnp.array([0.0, 1.0])
        # sample 0: unclipped err 1, clipped value 0.2 -> err 0.04; max = 1. sample 1: err 1 both ways.
        np.testing.assert_allclose(loss(value, old, target, 0.2), 0.5 * (1.0 + 1.0) / 2, rtol=1e-6)
        value = jnp.array([0.5, 0.0])
        target = jnp.array([1.0, 0.0])  # clipped prediction 0.2 is further from the target: (0.8)^2
        np.testing.assert_allclose(loss(value, old, target, 0.2), 0.5 * (0.64 + 0.0) / 2, rtol=1e-5)

    def test_losses_reject_mismatched_shapes(self):
        with self.assertRaises(AssertionError):   # a [B] advantage against [B, N] log-probs
            ppo.clipped_surrogate(jnp.zeros((4, 2)), jnp.zeros((4, 2)), jnp.zeros(4), 0.2)
        with self.assertRaises(AssertionError):
            ppo.value_loss(jnp.zeros((4, 1)), jnp.zeros((4, 1)), jnp.zeros((4, 1)), 0.2)

    @chex.variants(with_jit=True, without_jit=True)
    def test_gaussian_log_prob_and_entropy_match_the_closed_form_on_owned_entries(self):
        rng = np.random.default_rng(0)
        mean, log_std, action = (rng.normal(size=(3, 4)).astype(np.float32) for _ in range(3))
        mask = networks.action_mask_for([4, 2, 1], 4)
        logp, ent = self.variant(lambda m, s, a: (networks.gaussian_log_prob(m, s, a, mask),
                                                  networks.gaussian_entropy(s, mask)))(mean, log_std, action)
        z = (action - mean) / np.exp(log_std)
        per_dim = -0.5 * z ** 2 - 0.5 * np.log(2 * np.pi) - log_std
        np.testing.assert_allclose(logp, np.where(mask, per_dim, 0).sum(-1), rtol=1e-5, atol=1e-5)
        per_dim = 0.5 + 0.5 * np.log(2 * np.pi) + log_std
        np.testing.assert_allclose(ent, np.where(mask, per_dim, 0).sum(-1), rtol=1e-5, atol=1e-5)

    @chex.variants(with_jit=True, without_jit=True)
    def test_categorical_log_prob_and_entropy_ignore_masked_actions(self):
        logits = jnp.array([[0.0, 1.0, 2.0], [3.0, networks.MASKED_LOGIT, 3.0]])
        action = jnp.array([2, 0], jnp.int32)
        logp, ent = self.variant(lambda l, a: (networks.categorical_log_prob(l, a),
                                               networks.categorical_entropy(l)))(logits, action)
        p0 = np.exp([0.0, 1.0, 2.0]) / np.exp([0.0, 1.0, 2.0]).sum()
        np.testing.assert_allclose(logp, [np.log(p0[2]), np.log(0.5)], rtol=1e-6)
        np.testing.assert_allclose(ent, [-(p0 * np.log(p0)).sum(), np.log(2.0)], rtol=1e-6)


def test_value_norm_running_statistics_match_numpy():
    rng = np.random.default_rng(0)
    a, b = rng.normal(3.0, 2.0, size=50), rng.normal(-1.0, 0.5, size=30)
    vn = ppo.value_norm_update(ppo.value_norm_update(ppo.value_norm_init(), jnp.asarray(a)), jnp.asarray(b))
    both = np.concatenate([a, b])
    np.testing.assert_allclose([vn.mean, vn.var], [both.mean(), both.var()], rtol=1e-4)
    x = jnp.asarray(both)
    np.testing.assert_allclose(ppo.denormalize(vn, ppo.normalize(vn, x)), both, rtol=1e-4, atol=1e-5)


def test_prop_4_3_joint_gradient_is_w_weighted_sum_of_local_gradients():
    """One state, 2 agents with softmax policies over 3 actions; exact expectations by enumeration.

    With A_tot(a) = sum_i w_i A_i(a_i) + C and a factorised joint policy,
    grad_theta E_pi[A_tot] = (w_1 grad_theta1 E_pi1[A_1], w_2 grad_theta2 E_pi2[A_2]).
    """
    rng = np.random.default_rng(3)
    k = 3
    theta = (jnp.asarray(rng.normal(size=k)), jnp.asarray(rng.normal(size=k)))
    a1, a2 = jnp.asarray(rng.normal(size=k)), jnp.asarray(rng.normal(size=k))
    w, c = jnp.array([0.4, 1.7]), 0.9
    a_tot = w[0] * a1[:, None] + w[1] * a2[None, :] + c    # [K, K]

    def joint(th):
        p1, p2 = jax.nn.softmax(th[0]), jax.nn.softmax(th[1])
        return jnp.sum(p1[:, None] * p2[None, :] * a_tot)

    def local(th_i, adv_i):
        return jnp.sum(jax.nn.softmax(th_i) * adv_i)

    g_joint = jax.grad(joint)(theta)
    np.testing.assert_allclose(g_joint[0], w[0] * jax.grad(local)(theta[0], a1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(g_joint[1], w[1] * jax.grad(local)(theta[1], a2), rtol=1e-5, atol=1e-6)
    # and the identity needs A_i to depend on a_i only: a cross term breaks it
    cross = a_tot + 0.5 * jnp.outer(a1, a2)
    g_cross = jax.grad(lambda th: jnp.sum(jax.nn.softmax(th[0])[:, None] * jax.nn.softmax(th[1])[None, :] * cross))(theta)
    assert not np.allclose(g_cross[0], w[0] * jax.grad(local)(theta[0], a1), atol=1e-3)


def test_prop_4_3_through_the_projects_ppo_loss():
    """Prop. 4.3 with `ppo.ppo_actor_loss` itself: at the old policy (ratio 1), the gradient for
    agent i of the PPO loss fed A_tot equals w_i times its gradient fed the local stream A_i.

    Exact, not in expectation: the batch lists joint actions with counts 16 pi_1(a_1) pi_2(a_2)
    (probabilities in quarters), so batch means are the policy's expectations."""
    from types import SimpleNamespace

    p1, p2 = np.array([0.5, 0.25, 0.25]), np.array([0.25, 0.5, 0.25])
    theta = (jnp.log(jnp.asarray(p1)), jnp.log(jnp.asarray(p2)))
    counts = np.rint(16 * np.outer(p1, p2)).astype(int)
    joint = np.array([(i, j) for i in range(3) for j in range(3) for _ in range(counts[i, j])])   # [16, 2]
    rng = np.random.default_rng(4)
    adv1, adv2 = rng.normal(size=3), rng.normal(size=3)
    w, c = np.array([0.4, 1.7]), 0.9
    local = np.stack([adv1[joint[:, 0]], adv2[joint[:, 1]]], axis=1)                # [16, 2] A_i(a_i)
    a_tot = w[0] * local[:, 0] + w[1] * local[:, 1] + c                             # [16]
    config = SimpleNamespace(clip_eps=0.2, ent_coef=0.0)

    def log_prob(th):
        return jnp.stack([jax.nn.log_softmax(th[0])[joint[:, 0]], jax.nn.log_softmax(th[1])[joint[:, 1]]], 1)

    old = jax.lax.stop_gradient(log_prob(theta))

    def loss(th, advantage):
        zeros = jnp.zeros((16,))
        batch = ppo.PPOBatch(obs=zeros, avail=zeros, action=jnp.asarray(joint), log_prob=old,
                             advantage=jnp.asarray(advantage, jnp.float32), global_state=zeros,
                             value_old=zeros, target=zeros, q_minus_v=zeros)
        return ppo.ppo_actor_loss(log_prob(th), jnp.zeros((16, 2)), batch, config)[0]

    g_tot = jax.grad(loss)(theta, np.repeat(a_tot[:, None], 2, axis=1))
    g_loc = jax.grad(loss)(theta, local)
    for i in range(2):
        np.testing.assert_allclose(g_tot[i], w[i] * g_loc[i], rtol=1e-5, atol=1e-6)
    # it is the policy gradient of E[A_tot] (minus, the loss is minimised), so the batch is exact
    exact = jax.grad(lambda th: jnp.sum(jax.nn.softmax(th[0])[:, None] * jax.nn.softmax(th[1])[None, :]
                                        * (w[0] * adv1[:, None] + w[1] * adv2[None, :] + c)))(theta)
    np.testing.assert_allclose(g_tot[0], -exact[0], rtol=1e-5, atol=1e-6)
    # a cross term (A_tot not a sum of per-agent terms) breaks it
    cross = a_tot + 2.0 * local[:, 0] * local[:, 1]
    g_cross = jax.grad(loss)(theta, np.repeat(cross[:, None], 2, axis=1))
    assert not np.allclose(g_cross[0], w[0] * g_loc[0], atol=1e-3)
