"""The paper's baselines on the shared pipeline: SL-MAPPO's BT ensemble (hand-computed loss with
soft ties, ranks held-out synthetic pairs), Online-IPL's AWBC loss (hand-computed, clipped),
the paper's literal local delta in a few jitted iterations, and one-place variant registration.
(Every variant on every real task: tests/algorithms/.)

(`imap_ga == imap` with one agent of weight 1 is tested in test_train.py.)
"""
import math
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from imap_jax import algorithms, awbc, ppo
from imap_jax.bt_reward_model import BTRewardModel, ensemble_bt_loss
from imap_jax.config import ConfigError, parse_overrides
from imap_jax.rollout import EpisodeBatch
from imap_jax.train import Trainer

TINY = ["NUM_ENVS=4", "ROLLOUT_LEN=16", "MINIBATCH_SIZE=32", "EPOCHS=2", "HIDDEN=16", "RM_HIDDEN=16",
        "RM_STEPS=2", "RM_PAIRS=4", "ENV_EPISODE_LENGTH=8", "TOTAL_STEPS=128"]
ITERS = 2


def softplus(x):
    return math.log1p(math.exp(x))


def _changed(a, b):
    return any(not np.allclose(x, y) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def _episodes(global_state, action, mask):
    """An EpisodeBatch with the fields the BT model reads; the others zero."""
    p, length = mask.shape
    zeros = jnp.zeros((p, length, 1, 1))
    return EpisodeBatch(obs=zeros, action=action, next_obs=zeros, global_state=global_state,
                        next_global_state=global_state, terminated=jnp.zeros((p, length), bool), mask=mask,
                        sparse_return=jnp.zeros((p,)), features=jnp.zeros((p, 1)))


# -- SL-MAPPO: the Bradley-Terry ensemble -----------------------------------------------------------

def test_ensemble_bt_loss_by_hand_with_soft_ties_and_masked_pairs():
    sum_a = jnp.array([[2.0, 0.0, 1.0, 5.0], [0.5, 0.0, -1.0, 5.0]])   # [M=2, P=4]
    sum_b = jnp.array([[0.0, 1.0, 1.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    p = jnp.array([1.0, 0.0, 0.5, 1.0])
    valid = jnp.array([True, True, True, False])   # the last pair is masked out
    total, per_member = ensemble_bt_loss(sum_a, sum_b, p, valid)
    # member 0: d = [2, -1, 0]; member 1: d = [0.5, 0, -2]
    m0 = (softplus(-2.0) + softplus(-1.0) + math.log(2.0)) / 3
    m1 = (softplus(-0.5) + math.log(2.0) + 0.5 * (softplus(2.0) + softplus(-2.0))) / 3
    np.testing.assert_allclose(per_member, [m0, m1], rtol=1e-6)
    np.testing.assert_allclose(total, m0 + m1, rtol=1e-6)
    # a tie (p = 0.5) pulls the two sums together: d(loss)/d(sum_a) = (sigmoid(d) - 0.5) / 3
    grad = jax.grad(lambda a: ensemble_bt_loss(a, sum_b, p, valid)[0])(sum_a)
    np.testing.assert_allclose(grad[1, 2], (1 / (1 + math.exp(2.0)) - 0.5) / 3, rtol=1e-5)
    np.testing.assert_allclose(grad[:, 3], 0.0)


@pytest.fixture(scope="module")
def bt_model():
    env = envs.make("toy_continuous")
    cfg = parse_overrides(["ENV=toy_continuous", "RM_HIDDEN=32", "RM_LR=3e-3"])
    return env, BTRewardModel(env, cfg)


def test_bt_model_loss_through_the_network_by_hand(bt_model):
    """Zero weights, output bias b_m: every step's reward is tanh(b_m), a sum is length * tanh(b_m)."""
    env, model = bt_model
    params = jax.tree_util.tree_map(jnp.zeros_like, model.init(jax.random.PRNGKey(0)).params)
    biases = jnp.array([[0.5], [-0.3], [1.0]])
    params["params"]["MLP_0"]["Dense_2"]["bias"] = biases
    length = 4
    mask_a = jnp.array([[True, True, True, False]])          # 3 steps vs 1 step
    mask_b = jnp.array([[True, False, False, False]])
    gs = jnp.ones((1, length, env.state_size))
    act = jnp.full((1, length, env.num_agents, env.action_size), 3.0)   # clipped to the bound
    ep_a, ep_b = _episodes(gs, act, mask_a), _episodes(gs, act, mask_b)
    loss, metrics = model.loss(params, ep_a, ep_b, jnp.array([0.5]), jnp.array([True]))
    d = 2.0 * np.tanh(np.array([0.5, -0.3, 1.0]))
    expected = sum(0.5 * (softplus(-x) + softplus(x)) for x in d)
    np.testing.assert_allclose(loss, expected, rtol=1e-5)
    assert metrics["rm/valid_pairs"] == 1
    # the input is [s, a_1, a_2] with actions clipped to +-1
    x = model.features(gs[0, 0], act[0, 0])
    np.testing.assert_allclose(x, np.concatenate([np.ones(env.state_size), np.ones(env.num_agents * 2)]))


def _true_reward(gs, action):
    """A known per-step team reward in [-1, 1] of the global state and joint action."""
    return 0.8 * jnp.tanh(gs[..., 0] - gs[..., 1] + action[..., 0, 0])


def _random_pairs(key, env, num_pairs, length):
    keys = jax.random.split(key, 6)
    lens = lambda k: jax.random.randint(k, (num_pairs, 1), length // 2, length + 1)  # noqa: E731
    steps = jnp.arange(length)[None, :]
    out = []
    for i in range(2):
        gs = jax.random.normal(keys[3 * i], (num_pairs, length, env.state_size))
        act = jax.random.uniform(keys[3 * i + 1], (num_pairs, length, env.num_agents, env.action_size),
                                 minval=-1.0, maxval=1.0)
        out.append(_episodes(gs, act, steps < lens(keys[3 * i + 2])))
    true_sum = [jnp.sum(jnp.where(e.mask, _true_reward(e.global_state, e.action), 0.0), axis=1) for e in out]
    p = (true_sum[0] > true_sum[1]).astype(jnp.float32)
    return out[0], out[1], p


def test_bt_model_ranks_held_out_synthetic_pairs(bt_model):
    env, model = bt_model
    length, num_pairs, steps = 8, 32, 100

    def accuracy(state, ep_a, ep_b, p):
        s_a = jnp.sum(jnp.where(ep_a.mask, model.rewards(state, ep_a).global_reward, 0.0), axis=1)
        s_b = jnp.sum(jnp.where(ep_b.mask, model.rewards(state, ep_b).global_reward, 0.0), axis=1)
        return jnp.mean((s_a > s_b) == (p > 0.5))

    def train(key):
        key_init, key_data, key_test = jax.random.split(key, 3)
        state0 = model.init(key_init)

        def step(state, k):
            ep_a, ep_b, p = _random_pairs(k, env, num_pairs, length)
            state, metrics = model.update_step(state, ep_a, ep_b, p, jnp.ones_like(p, bool))
            return state, metrics["rm/pref_loss"]

        state, losses = jax.lax.scan(step, state0, jax.random.split(key_data, steps))
        test = _random_pairs(key_test, env, 512, length)
        return accuracy(state0, *test), accuracy(state, *test), losses

    before, after, losses = jax.jit(train)(jax.random.PRNGKey(3))
    assert after > 0.9, after
    assert before < 0.8
    assert losses[-20:].mean() < 0.5 * losses[:20].mean()


# -- Online-IPL: advantage-weighted behaviour cloning ----------------------------------------------

def test_awbc_loss_by_hand_with_clipping():
    beta = 2.0
    config = SimpleNamespace(ent_coef=0.1)   # PPOSettings' ENT_COEF; the temperature is an argument
    log_prob = jnp.array([[-1.0, -2.0], [-0.5, -0.5], [-3.0, -1.0]])      # [B=3, N=2]
    entropy = jnp.array([[1.0, 1.0], [2.0, 0.0], [0.5, 0.5]])
    q_minus_v = jnp.array([0.0, beta * math.log(2.0), 20.0 * beta])        # weights 1, 2, 100 (clipped)
    batch = SimpleNamespace(q_minus_v=q_minus_v)
    loss, metrics = awbc.awbc_actor_loss(log_prob, entropy, batch, config, beta)
    w = np.array([1.0, 2.0, awbc.MAX_WEIGHT])
    expected = -np.mean(np.sum(w[:, None] * np.asarray(log_prob) + 0.1 * np.asarray(entropy), axis=1))
    np.testing.assert_allclose(loss, expected, rtol=1e-5)
    np.testing.assert_allclose(metrics["awbc/clip_frac"], 1 / 3, rtol=1e-6)
    grad_lp, grad_qv = jax.grad(
        lambda lp, qv: awbc.awbc_actor_loss(lp, entropy, SimpleNamespace(q_minus_v=qv), config, beta)[0],
        argnums=(0, 1))(log_prob, q_minus_v)
    np.testing.assert_allclose(grad_lp, -np.repeat(w[:, None], 2, axis=1) / 3, rtol=1e-5)
    np.testing.assert_allclose(grad_qv, 0.0)            # the weight carries no gradient
    assert np.isfinite(awbc.awbc_weights(jnp.array([1e6]), beta)).all()


def test_awbc_own_temperature_and_batch_normalisation():
    """AWBC_BETA replaces BETA in the weights (BETA, the Extreme-V temperature, untouched);
    AWBC_NORM divides Q_tot - V_tot by its batch std, so the weights no longer depend on the
    implicit reward's scale."""
    log_prob = jnp.array([[-1.0], [-2.0], [-0.5]])
    entropy = jnp.zeros((3, 1))
    q_minus_v = jnp.array([0.01, -0.02, 0.03])
    own = SimpleNamespace(ent_coef=0.0)
    _, metrics = awbc.awbc_actor_loss(log_prob, entropy, SimpleNamespace(q_minus_v=q_minus_v), own,
                                      awbc.temperature(0.01, 2.0))
    np.testing.assert_allclose(metrics["awbc/weight_mean"], np.mean(np.exp(np.array([1.0, -2.0, 3.0]))), rtol=1e-5)
    assert awbc.temperature(None, 2.0) == 2.0 and awbc.temperature(0.01, 2.0) == 0.01
    normed = awbc.normalize_q_minus_v(q_minus_v)
    np.testing.assert_allclose(np.std(normed), 1.0, rtol=1e-5)
    np.testing.assert_allclose(awbc.normalize_q_minus_v(1000.0 * q_minus_v), normed, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(normed) * np.std(q_minus_v), q_minus_v, rtol=1e-5)  # mean kept


def test_awbc_keys_are_checked_before_compiling():
    with pytest.raises(ConfigError, match="AWBC_BETA / AWBC_NORM"):
        parse_overrides(["ENV=toy_continuous", "ALGO=imap", "AWBC_BETA=0.2"])
    with pytest.raises(ConfigError, match="AWBC_BETA / AWBC_NORM"):
        parse_overrides(["ENV=toy_continuous", "ALGO=sparse_mappo", "AWBC_NORM=true"])
    with pytest.raises(ConfigError, match="AWBC_BETA=-1.0 must be positive"):
        parse_overrides(["ENV=toy_continuous", "ALGO=online_ipl", "AWBC_BETA=-1"])
    cfg = parse_overrides(["ENV=toy_continuous", "ALGO=online_ipl", "AWBC_BETA=0.2", "AWBC_NORM=true"])
    assert (cfg.awbc_beta, cfg.awbc_norm, cfg.beta) == (0.2, True, 2.0)


# -- the paper's literal local delta, a few jitted iterations ------------------------------------------
# Every registered variant runs on every real task in tests/algorithms/ (exact delta); here `imap`
# runs with the paper's literal local delta on a toy task.

def test_paper_literal_delta_iterations_break_prop42():
    trainer = Trainer(parse_overrides(["ENV=toy_continuous", "ALGO=imap", "LOCAL_DELTA=paper"] + TINY))
    state0 = trainer.init(jax.random.PRNGKey(0))
    state, metrics = jax.jit(lambda s: trainer.chunk(s, ITERS))(state0)
    metrics = jax.device_get(metrics)
    for name, value in metrics.items():
        if name not in ("train/episode_return", "train/episode_length"):
            assert np.isfinite(value).all(), name
    assert _changed(state0.params.actor, state.params.actor)
    assert (metrics["rm/valid_pairs"] > 0).any() and _changed(state0.rm_state, state.rm_state)
    assert metrics["adv/prop42_gap"][-1] > 1e-3       # n = 2 agents: the literal delta breaks Prop. 4.2


# -- adding a variant touches one place ------------------------------------------------------------------

def test_a_new_variant_is_one_record(monkeypatch):
    new = algorithms.Variant("bt_awbc", "learned_bt", "global", policy_loss="awbc")
    monkeypatch.setitem(algorithms.VARIANTS, new.name, new)
    trainer = Trainer(parse_overrides(["ENV=toy_discrete", "ALGO=bt_awbc"] + TINY))
    assert isinstance(trainer.source, BTRewardModel) and trainer.judge is not None
    assert ppo.POLICY_LOSSES[trainer.variant.policy_loss] is awbc.awbc_actor_loss
    bad = algorithms.Variant("bt_local", "learned_bt", "local")
    monkeypatch.setitem(algorithms.VARIANTS, bad.name, bad)
    with pytest.raises(ConfigError, match="no local rewards"):
        Trainer(parse_overrides(["ENV=toy_discrete", "ALGO=bt_local"] + TINY))
