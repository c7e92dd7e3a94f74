"""ACTOR=gru: the recurrent actor's reset and memory, PPO's replay of stored hidden states
(ratio 1 before any update), jitted training on a toy and a combat scenario, config errors."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imap_jax import evaluate, networks, ppo
from imap_jax.config import ConfigError, parse_overrides
from imap_jax.rollout import init_rollout_state, make_rollout
from imap_jax.train import Trainer

EP_LEN, T, E = 5, 12, 4    # T not a multiple of EP_LEN: the second rollout starts mid-episode
GRU = 8
TINY = [f"NUM_ENVS={E}", f"ROLLOUT_LEN={T}", f"MINIBATCH_SIZE={2 * T}", "EPOCHS=2", "HIDDEN=16",
        f"GRU_HIDDEN={GRU}", "RM_HIDDEN=16", "RM_STEPS=2", "RM_PAIRS=4", f"ENV_EPISODE_LENGTH={EP_LEN}",
        "ACTOR=gru", f"TOTAL_STEPS={3 * T * E}"]
TOL = 1e-5      # float32 replay vs rollout
EXACT = 1e-7    # identical inputs and carry: the same numbers
MOVED = 1e-5    # a real dependence (init output layer is scaled 0.01, so log-probs move little)


def _config(env, *extra):
    return parse_overrides([f"ENV={env}"] + TINY + list(extra))


def _batch(traj, carry0):
    """Time-major recurrent PPOBatch of a trajectory (advantages and targets are placeholders)."""
    zeros = jnp.zeros(traj.reward.shape)
    return ppo.PPOBatch(
        obs=traj.obs, avail=traj.avail, action=traj.action, log_prob=traj.log_prob,
        advantage=jnp.ones(traj.log_prob.shape), global_state=traj.global_state, value_old=zeros,
        target=zeros, q_minus_v=zeros, first=traj.first, carry0=carry0)


def _trained(trainer, iterations):
    """Init and `iterations` training iterations in one jit: `-> (state0, state, metrics)`."""
    def run(key):
        state0 = trainer.init(key)
        return (state0,) + trainer.chunk(state0, iterations)
    return jax.device_get(jax.jit(run)(jax.random.PRNGKey(0)))


@pytest.fixture(scope="module")
def discrete():
    """IMAP with the GRU actor (shared weights) on the discrete toy: the trainer, its initial
    state and jitted `collect` / `learn` (the rollout fixture and the training test share them)."""
    trainer = Trainer(_config("toy_discrete", "ALGO=imap", "EPOCHS=1", "RM_STEPS=1", "RM_PAIRS=2"))
    collect = jax.jit(trainer.collect)
    learn = jax.jit(lambda s, traj, pairs: trainer.learn(s, traj, pairs, *trainer.label(s, pairs)))
    return trainer, jax.jit(trainer.init)(jax.random.PRNGKey(0)), collect, learn


@pytest.fixture(scope="module", params=["discrete-shared", "continuous-per-agent"])
def rolled(request):
    """Two consecutive jitted rollouts of a GRU policy; the second starts from a non-zero carry."""
    if request.param == "discrete-shared":
        trainer, state0, collect, _ = request.getfixturevalue("discrete")
        params = state0.params.actor
        state, _, _ = collect(state0)
        state, traj, _ = collect(state)
        rs = state.rollout
    else:
        trainer = Trainer(_config("toy_continuous", "SHARE_PARAMS=false", "ALGO=sparse_mappo"))
        params, rs = jax.jit(lambda k0, k1: (trainer.policy.init(k0), init_rollout_state(
            trainer.env, k1, E, trainer.tape_len, trainer.buffer_episodes, trainer.policy.initial_carry(E))))(
            jax.random.PRNGKey(0), jax.random.PRNGKey(1))
        rollout = jax.jit(trainer.rollout)
        rs, _ = rollout(params, rs, jax.random.PRNGKey(2))
        rs, traj = rollout(params, rs, jax.random.PRNGKey(3))
    replay = jax.jit(lambda p, c, tr: networks.sequence_log_prob_entropy(
        trainer.policy, p, c, tr.obs, tr.avail, tr.action, tr.first))
    return trainer, params, rs, traj, replay


def test_rollout_keeps_the_hidden_state_and_its_start(rolled):
    trainer, _, rs, traj, _ = rolled
    assert rs.actor_carry.shape == rs.start_carry.shape == (E, trainer.env.num_agents, GRU)
    assert traj.first.shape == (T, E)
    # first[t] is exactly "the previous step ended an episode" (and the run's very first step)
    np.testing.assert_array_equal(traj.first[1:], traj.done[:-1])
    assert np.any(np.abs(rs.start_carry) > 1e-3), "the second rollout should start from a live carry"
    with pytest.raises(TypeError, match="recurrent"):   # the carry-less API refuses, loudly
        trainer.policy.sample(None, traj.obs[0, 0], traj.avail[0, 0], jax.random.PRNGKey(0))


def test_hidden_state_is_reset_at_episode_starts(rolled):
    """At a first step the rollout's log-prob equals one computed from a zero carry, and a
    garbage carry is ignored when the step is flagged first."""
    trainer, params, _, traj, _ = rolled
    pol = trainer.policy
    step = jax.jit(jax.vmap(jax.vmap(pol.log_prob_entropy_step, in_axes=(None, 0, 0, 0, 0, 0)),
                            in_axes=(None, 0, 0, 0, 0, 0)))
    garbage = jnp.full(traj.obs.shape[:3] + (GRU,), 3.0)
    zeros = jnp.zeros_like(garbage)
    flagged = jnp.ones(traj.first.shape, bool)
    _, lp_garbage_reset, _ = step(params, garbage, traj.obs, traj.avail, flagged, traj.action)
    _, lp_zero, _ = step(params, zeros, traj.obs, traj.avail, ~flagged, traj.action)
    first = np.asarray(traj.first)
    assert first.sum() >= E
    np.testing.assert_allclose(lp_zero, lp_garbage_reset, atol=TOL)
    np.testing.assert_allclose(np.asarray(lp_zero)[first], np.asarray(traj.log_prob)[first], atol=TOL)
    # elsewhere the rollout's log-probs came from a live carry, not a zero one
    assert np.max(np.abs(np.asarray(lp_zero)[~first] - np.asarray(traj.log_prob)[~first])) > MOVED


def test_actor_remembers_within_an_episode_and_forgets_across(rolled):
    """Changing one observation changes later log-probs of the same episode only."""
    trainer, params, rs, traj, replay = rolled
    first = np.asarray(traj.first)
    env = int(np.argmax(first.sum(axis=0) >= 2))          # an env with two episode starts
    starts = np.flatnonzero(first[:, env])
    assert len(starts) >= 2 and starts[1] - starts[0] >= 2
    t0, t_next = starts[0], starts[1]
    base, _ = replay(params, rs.start_carry, traj)
    perturbed = traj._replace(obs=traj.obs.at[t0, env].add(1.0))
    moved, _ = replay(params, rs.start_carry, perturbed)
    diff = np.abs(np.asarray(moved) - np.asarray(base))     # [T, E, N]
    assert diff[t0 + 1:t_next, env].max() > MOVED           # memory: later steps of the episode move
    assert diff[t_next:, env].max() < EXACT                 # reset: the next episode does not
    assert np.delete(diff, env, axis=1).max() < EXACT       # other envs untouched
    assert diff[:t0, env].max() < EXACT                     # the past untouched


def test_ppo_replay_reproduces_rollout_log_probs(rolled):
    """Env-axis minibatches replayed from the stored start carry give ratio 1 before any update."""
    trainer, params, rs, traj, _ = rolled
    cfg = trainer.config
    batch = _batch(traj, rs.start_carry)
    mbs = ppo.env_minibatches(batch, jax.random.permutation(jax.random.PRNGKey(3), E), cfg.num_minibatches)
    assert mbs.obs.shape[:3] == (cfg.num_minibatches, T, E // cfg.num_minibatches)
    first_mb = jax.tree_util.tree_map(lambda x: x[0], mbs)
    log_prob, _ = jax.jit(lambda p, b: ppo.recurrent_log_prob_entropy(trainer.policy, p, b))(params, first_mb)
    stored = ppo.flatten_steps(first_mb).log_prob
    np.testing.assert_allclose(log_prob, stored, atol=TOL)
    _, metrics = ppo.ppo_actor_loss(log_prob, jnp.zeros_like(log_prob), ppo.flatten_steps(first_mb), cfg)
    assert float(metrics["ppo/clip_frac"]) == 0.0
    # the stored carry matters: replaying from zeros gets the steps before the first reset wrong
    from_zero, _ = networks.sequence_log_prob_entropy(
        trainer.policy, params, jnp.zeros_like(rs.start_carry), traj.obs, traj.avail, traj.action, traj.first)
    assert np.max(np.abs(np.asarray(from_zero) - np.asarray(traj.log_prob))) > MOVED


def test_chunked_replay_reproduces_rollout_log_probs(rolled):
    """RNN_CHUNK: L-step chunks replayed from the carries stored at their starts give the rollout's
    log-probs (ratio 1 before any update); the stored carries matter (chunks start mid-episode).
    Only a rollout built with `store_carry` keeps them: the trainer's, at RNN_CHUNK=0, does not."""
    trainer, params, rs, traj, replay = rolled
    assert traj.carry == ()
    rs, traj = jax.jit(make_rollout(trainer.env, trainer.policy, T, store_carry=True))(
        params, rs, jax.random.PRNGKey(4))
    assert traj.carry.shape == (T, E, trainer.env.num_agents, GRU)
    np.testing.assert_array_equal(traj.carry[0], rs.start_carry)
    L = 4
    chunks = ppo.time_chunks(_batch(traj, rs.start_carry), traj.carry, L)
    assert chunks.obs.shape[:2] == (L, T // L * E) and chunks.carry0.shape[0] == T // L * E
    k, e = 2, 1                                  # chunk k of env e is sequence k * E + e
    np.testing.assert_array_equal(chunks.obs[:, k * E + e], traj.obs[k * L:(k + 1) * L, e])
    np.testing.assert_array_equal(chunks.carry0[k * E + e], traj.carry[k * L, e])
    log_prob, _ = replay(params, chunks.carry0, chunks)
    np.testing.assert_allclose(log_prob, chunks.log_prob, atol=TOL)
    from_zero, _ = replay(params, jnp.zeros_like(chunks.carry0), chunks)
    assert np.max(np.abs(np.asarray(from_zero) - np.asarray(chunks.log_prob))) > MOVED


def test_gru_training_iterations_with_time_chunks():
    trainer = Trainer(_config("toy_discrete", "ALGO=sparse_mappo", "RNN_CHUNK=3", "NUM_ENVS=2",
                              f"MINIBATCH_SIZE={T // 2}", f"TOTAL_STEPS={2 * T}"))
    assert trainer.config.num_minibatches == 4    # more minibatches than envs: only chunks allow it
    _check_trained(trainer, *_trained(trainer, 2), 2)


@pytest.fixture(scope="module")
def toy_trained(discrete):
    trainer, state0, collect, learn = discrete
    state, history = state0, []
    for _ in range(3):
        state, metrics = learn(*collect(state))
        history.append(jax.device_get(metrics))
    return trainer, state0, state, jax.tree_util.tree_map(lambda *xs: np.stack(xs), *history)


def _changed(a, b):
    leaves = zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b))
    return any(not np.allclose(x, y) for x, y in leaves)


def _check_trained(trainer, state0, state, metrics, num_envs):
    assert _changed(state0.params.actor, state.params.actor)
    assert "GRUCell_0" in str(jax.tree_util.tree_structure(state.params.actor))
    for name, value in metrics.items():
        if not name.startswith("train/episode_"):
            assert np.all(np.isfinite(value)), name
    assert np.all(np.isfinite(jax.tree_util.tree_leaves(state.params.actor)[0]))
    assert state.rollout.actor_carry.shape == (num_envs, trainer.env.num_agents, GRU)


def test_gru_training_iterations_on_toy_discrete(toy_trained):
    trainer, state0, state, metrics = toy_trained
    _check_trained(trainer, state0, state, metrics, E)
    assert int(state.iteration) == 3


def _greedy_returns(trainer, actor, keys, reset_every_step):
    """Reference greedy episodes stepped here: the carry kept from step to step (reset at the
    first step only), or reset at every step. `-> [episodes]` returns."""
    env = trainer.env
    act = jax.vmap(lambda c, o, a, f: evaluate.deterministic_action(trainer.policy, actor, c, o, a, f))
    s = jax.vmap(env.reset)(keys)
    carry, ret, finished = trainer.policy.initial_carry(len(keys)), np.zeros(len(keys)), np.zeros(len(keys), bool)
    for t in range(env.episode_length):
        first = jnp.full(len(keys), reset_every_step or t == 0)
        carry, action = act(carry, s.obs, s.avail_actions, first)
        s = jax.vmap(env.step)(s, action)
        ended = np.asarray(s.done) & ~finished
        ret, finished = np.where(ended, np.asarray(s.metrics["episode_return"]), ret), finished | ended
    assert finished.all()
    return ret


def test_gru_greedy_evaluation_carries_the_hidden_state(toy_trained):
    """The evaluator's returns equal greedy episodes that carry the GRU state, and differ from
    ones that reset it at every step (so an evaluator that reset it would fail here)."""
    trainer, _, state, _ = toy_trained
    episodes = 8
    actor = jax.tree_util.tree_map(lambda x: x[None], state.params.actor)   # one seed
    scores = evaluate.evaluate_params(trainer, actor, episodes=episodes)
    assert scores["return"].shape == (1, episodes)
    keys = jax.random.split(jax.random.split(jax.random.PRNGKey(0), 1)[0], episodes)  # evaluate_params' keys
    carried = _greedy_returns(trainer, state.params.actor, keys, reset_every_step=False)
    reset = _greedy_returns(trainer, state.params.actor, keys, reset_every_step=True)
    np.testing.assert_allclose(scores["return"][0], carried, rtol=1e-6)
    assert not np.allclose(carried, reset)


def test_gru_loaded_policy_carries_the_hidden_state_like_the_trained_actor(toy_trained, tmp_path):
    """`imap_jax.load_policy` of a GRU run: `(carry, actions)` step by step from
    `initial_carry()`, equal to the greedy step of the trained state's actor over an episode."""
    import imap_jax
    from imap_jax.checkpoint import save_actor, write_json_atomic

    trainer, _, state, _ = toy_trained
    write_json_atomic(tmp_path / "config.json", trainer.config.to_dict())
    save_actor(tmp_path, jax.tree_util.tree_map(lambda x: x[None], state.params.actor), 3)
    policy = imap_jax.load_policy(tmp_path)
    assert policy.recurrent and policy.initial_carry().shape == (trainer.env.num_agents, GRU)
    act = jax.jit(policy)
    ref = jax.jit(lambda c, o, a, f: evaluate.deterministic_action(trainer.policy, state.params.actor, c, o, a, f))
    s = trainer.env.reset(jax.random.PRNGKey(2))
    carry, ref_carry = policy.initial_carry(), jnp.zeros((trainer.env.num_agents, GRU))
    for t in range(EP_LEN):
        carry, actions = act(s.obs, s.avail_actions, carry=carry)
        ref_carry, expected = ref(ref_carry, s.obs, s.avail_actions, t == 0)
        np.testing.assert_array_equal(actions, expected)
        np.testing.assert_allclose(carry, ref_carry, atol=EXACT)
        s = trainer.env.step(s, actions)
    assert np.abs(np.asarray(carry)).max() > 0
    with pytest.raises(TypeError, match="initial_carry"):
        policy(s.obs, s.avail_actions)


def test_gru_training_iterations_on_combat():
    trainer = Trainer(parse_overrides(
        ["ENV=protoss_5_vs_5", "ALGO=sparse_mappo", "NUM_ENVS=2", "ROLLOUT_LEN=8", "MINIBATCH_SIZE=8",
         "EPOCHS=1", "HIDDEN=16", f"GRU_HIDDEN={GRU}", "ENV_EPISODE_LENGTH=6", "ACTOR=gru",
         "TOTAL_STEPS=32"]))
    _check_trained(trainer, *_trained(trainer, 2), 2)


@pytest.mark.parametrize("args, phrase", [
    (["ENV=toy_discrete", "ACTOR=gru", "NUM_ENVS=6", "ROLLOUT_LEN=4", "MINIBATCH_SIZE=6"],
     "the 4 minibatches (NUM_ENVS*ROLLOUT_LEN/MINIBATCH_SIZE) must divide NUM_ENVS=6"),
    (["ENV=toy_discrete", "ACTOR=gru", "NUM_ENVS=6", "ROLLOUT_LEN=4", "MINIBATCH_SIZE=6"],
     "set MINIBATCH_SIZE to ROLLOUT_LEN=4 times a divisor of NUM_ENVS (4, 8, 12, 24)"),
    (["ENV=toy_discrete", "ACTOR=gru", "GRU_HIDDEN=0"], "GRU_HIDDEN=0 must be at least 1"),
    (["ENV=toy_discrete", "ACTOR=gru", "NUM_ENVS=4", "ROLLOUT_LEN=12", "MINIBATCH_SIZE=12", "RNN_CHUNK=5"], "RNN_CHUNK=5 must divide ROLLOUT_LEN=12"),
    (["ENV=toy_discrete", "NUM_ENVS=4", "ROLLOUT_LEN=12", "MINIBATCH_SIZE=12", "RNN_CHUNK=4"], "it needs ACTOR=gru"),
    (["ENV=toy_discrete", "ACTOR=gru", "NUM_ENVS=3", "ROLLOUT_LEN=4", "MINIBATCH_SIZE=2", "RNN_CHUNK=4"],
     "cuts the batch into 3 chunks (ROLLOUT_LEN/RNN_CHUNK*NUM_ENVS), which the 6 minibatches"),
])
def test_gru_config_errors(args, phrase):
    with pytest.raises(ConfigError) as err:
        parse_overrides(args)
    assert phrase in str(err.value)


def test_gru_config_accepts_env_groups_and_mlp_keeps_step_minibatches():
    cfg = parse_overrides(["ENV=toy_discrete", "ACTOR=gru", "NUM_ENVS=6", "ROLLOUT_LEN=4",
                           "MINIBATCH_SIZE=8"])
    assert (cfg.num_minibatches, cfg.num_envs // cfg.num_minibatches) == (3, 2)
    # the same minibatch split is fine for the MLP actor, which shuffles steps
    parse_overrides(["ENV=toy_discrete", "NUM_ENVS=6", "ROLLOUT_LEN=4", "MINIBATCH_SIZE=6"])
    # and for the GRU actor with time chunks (12 two-step chunks in 4 minibatches)
    parse_overrides(["ENV=toy_discrete", "ACTOR=gru", "NUM_ENVS=6", "ROLLOUT_LEN=4", "MINIBATCH_SIZE=6",
                     "RNN_CHUNK=2"])
