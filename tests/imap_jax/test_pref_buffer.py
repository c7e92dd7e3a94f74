"""Algorithm 1's preference buffer P (PREF_BUFFER) and staggered episode phases (STAGGER) on the
toy tasks: P is FIFO, holds copies of real episodes with their labels, the Q-step samples from it
in iterations that add nothing, a host judge labels each pair once; staggered envs end their
episodes at different phases, at the limit, and their first partial episodes are never paired."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imap_jax import preferences
from imap_jax.config import ConfigError, parse_overrides
from imap_jax.judges import base, registry
from imap_jax.rollout import EpisodeBatch, make_rollout, usable_episodes
from imap_jax.host import Runner
from imap_jax.train import Trainer

EP_LEN, ROLL = 16, 4          # lock step: new episodes in one iteration out of four
BASE = ["ENV=toy_continuous", "ALGO=imap", "NUM_ENVS=4", f"ROLLOUT_LEN={ROLL}", "MINIBATCH_SIZE=16",
        "EPOCHS=1", "HIDDEN=8", "RM_HIDDEN=8", "RM_STEPS=2", "RM_PAIRS=4", f"ENV_EPISODE_LENGTH={EP_LEN}",
        "PREF_BUFFER=12", "PREF_NEW=fresh", "TIES=half"]
ITERS = 12


def _batch(values, length=3):
    """A stand-in EpisodeBatch `[K, length, ...]` whose every field carries the pair's number."""
    v = jnp.asarray(values, jnp.float32)
    k = v.shape[0]
    col = lambda *shape: jnp.broadcast_to(v.reshape((k,) + (1,) * len(shape)), (k,) + shape)  # noqa: E731
    return EpisodeBatch(obs=col(length, 1, 1), action=col(length, 1, 1), next_obs=col(length, 1, 1),
                        global_state=col(length, 1), next_global_state=col(length, 1),
                        terminated=jnp.zeros((k, length), bool), mask=jnp.ones((k, length), bool),
                        sparse_return=v, features=col(1))


def test_pref_buffer_is_fifo_over_valid_pairs():
    @jax.jit
    def run():
        empty = preferences.compact_episodes(_batch(np.zeros(5)))
        buf = preferences.PrefBuffer(empty, empty, jnp.zeros(5), jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))
        buf = preferences.pref_buffer_add(buf, _batch([1, 2, 3, 4]), _batch([-1, -2, -3, -4]),
                                          jnp.array([1.0, 0.0, 1.0, 0.5]), jnp.array([True, False, True, True]))
        first = buf
        buf = preferences.pref_buffer_add(buf, _batch([5, 6, 7, 8]), _batch([-5, -6, -7, -8]),
                                          jnp.array([0.0, 1.0, 1.0, 1.0]), jnp.array([True, True, True, False]))
        slots, ok = preferences.pref_buffer_sample(buf, jax.random.PRNGKey(0), (200,))
        return first, buf, slots, ok

    first, buf, slots, ok = jax.device_get(run())
    assert int(first.count) == 3 and int(first.ptr) == 3                      # the invalid pair 2 is not added
    np.testing.assert_array_equal(first.a.sparse_return, [1, 3, 4, 0, 0])
    # 3 + 3 pairs in 5 slots: the oldest (pair 1) is overwritten by the newest
    np.testing.assert_array_equal(buf.a.sparse_return, [7, 3, 4, 5, 6])
    np.testing.assert_array_equal(buf.b.obs[:, 0, 0, 0], [-7, -3, -4, -5, -6])
    np.testing.assert_array_equal(buf.p_a_better, [1.0, 1.0, 0.5, 0.0, 1.0])
    assert int(buf.count) == 5 and int(buf.ptr) == 1
    assert ok.all() and set(np.unique(slots)) == set(range(5))


JUDGED = []   # sizes of the host judge's calls


def _counting_rule(env, config):
    """The rule judge as a host judge that records how many pairs each call labels."""
    def judge(fa, fb, ra, rb):
        JUDGED.append(len(ra))
        return base.rule_labels(ra, rb, config.ties)
    return base.Judge(judge, host=True)


@pytest.fixture(scope="module")
def counting_rule_judge():
    """`JUDGE=counting_rule` while this module's runs are built."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setitem(registry.JUDGES, "counting_rule", _counting_rule)
        yield


@pytest.fixture(scope="module")
def trained(counting_rule_judge):
    """ITERS iterations with P on one seed, labels from a host judge (collect -> judge -> learn;
    the fused path with P is covered by tests/imap_jax/test_checkpoint_resume.py)."""
    JUDGED.clear()
    runner = Runner(parse_overrides(BASE + [f"TOTAL_STEPS={ITERS * 4 * ROLL}", "JUDGE=counting_rule"]))
    assert runner.trainer.host_judge
    state, metrics = runner.run_iterations(runner.init(runner.keys()), ITERS)
    return runner, jax.device_get(state), jax.device_get(metrics), list(JUDGED)


def test_pref_buffer_holds_labelled_episodes_and_feeds_the_q_step(trained):
    runner, state, metrics, _ = trained
    added, held = metrics["pref/added"][0], metrics["pref/buffer_pairs"][0]
    total = np.cumsum(added)
    np.testing.assert_array_equal(held, np.minimum(total, 12))
    assert total[-1] > 12                                          # P wrapped around
    idle = (added == 0) & (total > 0)
    assert idle.any()                                              # iterations without new episodes ...
    assert (metrics["rm/valid_pairs"][0][idle] > 0).all()          # ... still train the reward model from P
    assert (metrics["rm/valid_pairs"][0][total == 0] == 0).all()
    pref = jax.tree_util.tree_map(lambda x: x[0], state.pref.buffer)
    ep_a, ep_b, p = jax.device_get(preferences.pref_buffer_take(pref, jnp.arange(12)))
    # the stored label is the rule judge's on the stored episodes' sparse returns
    ra, rb = ep_a.sparse_return, ep_b.sparse_return
    np.testing.assert_array_equal(p, np.where(ra > rb, 1.0, np.where(ra < rb, 0.0, 0.5)))
    # the stored episodes are real episodes: toy obs carry the time fraction t / EP_LEN at step t
    # (and the reached obs (t + 1) / EP_LEN), rebuilt from P's compact o_0..o_L
    for ep in (ep_a, ep_b):
        length = ep.mask.sum(1)
        assert (length >= 1).all() and (length <= EP_LEN).all()
        t = np.broadcast_to(np.arange(EP_LEN) / EP_LEN, ep.mask.shape)
        for obs, shift in ((ep.obs, 0.0), (ep.next_obs, 1.0 / EP_LEN)):
            np.testing.assert_allclose(np.where(ep.mask, obs[:, :, 0, 2], 0.0), np.where(ep.mask, t + shift, 0.0),
                                       atol=1e-6)
        np.testing.assert_array_equal(ep.next_global_state[:, :-1], ep.global_state[:, 1:])
    assert not np.array_equal(ep_a.obs, ep_b.obs)
    assert pref.a.next_obs == () and pref.a.obs.shape[1] == EP_LEN + 1        # compact storage


def test_host_judge_labels_each_pair_once(trained):
    _, _, metrics, judged = trained
    assert sum(judged) == metrics["pref/added"].sum()              # every pair added was judged, once
    assert 0 < len(judged) < ITERS                                 # no call in iterations without new pairs


def test_a_labelling_budget_bounds_the_pairs_judged_per_iteration(counting_rule_judge):
    """PREF_LABELS=3: the host judge is asked about at most 3 pairs per iteration, each added to P
    once; the reward model still trains on P's pairs in every later iteration."""
    JUDGED.clear()
    runner = Runner(parse_overrides(BASE + [f"TOTAL_STEPS={ITERS * 4 * ROLL}", "JUDGE=counting_rule",
                                            "PREF_LABELS=3"]))
    _, metrics = jax.device_get(runner.run_iterations(runner.init(runner.keys()), ITERS))
    added = metrics["pref/added"][0]
    assert JUDGED and max(JUDGED) <= 3 and sum(JUDGED) == added.sum()
    assert (added <= 3).all() and (added == 3).any()
    assert (metrics["rm/valid_pairs"][0][np.cumsum(added) > 0] > 0).all()


def test_pref_buffer_config_checks():
    with pytest.raises(ConfigError, match="PREF_BUFFER"):
        parse_overrides(BASE + ["PREF_BUFFER=7"])              # below RM_STEPS * RM_PAIRS = 8 new pairs
    with pytest.raises(ConfigError, match="PREF_BUFFER"):
        parse_overrides(BASE + ["PREF_BUFFER=-1"])
    with pytest.raises(ConfigError, match="PREF_NEW"):
        parse_overrides(BASE + ["PREF_NEW=old"])
    with pytest.raises(ConfigError, match="PREF_LABELS=9"):
        parse_overrides(BASE + ["PREF_LABELS=9"])              # more than the 8 pairs drawn per iteration
    with pytest.raises(ConfigError, match="PREF_LABELS=-1"):
        parse_overrides(BASE + ["PREF_LABELS=-1"])


def test_stagger_decorrelates_episode_phases():
    num_envs, steps = 8, 3 * EP_LEN
    cfg = parse_overrides(["ENV=toy_discrete", "STAGGER=true", f"NUM_ENVS={num_envs}", "ROLLOUT_LEN=8",
                           "MINIBATCH_SIZE=16", "HIDDEN=8", "RM_HIDDEN=8", f"ENV_EPISODE_LENGTH={EP_LEN}",
                           f"BUFFER_EPISODES={4 * num_envs}", f"TAPE_LEN={4 * EP_LEN}"])
    trainer = Trainer(cfg)
    rollout = make_rollout(trainer.env, trainer.policy, steps)

    @jax.jit
    def go(key):
        state = trainer.init(key)
        rs, traj = rollout(state.params.actor, state.rollout, jax.random.PRNGKey(9))
        pairs = preferences.sample_pairs(rs.index, rs.counter, trainer.tape_len, jax.random.PRNGKey(3), (64,))
        return state.rollout, rs, traj, pairs

    rs0, rs, traj, pairs = jax.device_get(go(jax.random.PRNGKey(0)))
    phase = rs0.env_state.metrics["episode_length"]
    assert len(set(phase.tolist())) >= 4                           # phases differ across envs
    assert ((rs0.ep_start < -trainer.tape_len) == (phase > 0)).all()  # warmed-up envs start partial
    ended = traj.truncated & ~traj.terminated
    assert (traj.episode_length[ended] == EP_LEN).all()            # every truncation at the limit
    first_done = np.argmax(traj.terminated | traj.truncated, axis=0)
    assert len(set(first_done.tolist())) >= 4                      # and the envs end at different steps
    # the first (partial) episode of a warmed-up env is in the ring but never usable or paired
    filled = rs.index.filled
    partial = filled & (rs.index.start < 0)
    assert partial.sum() == (phase > 0).sum()
    ok = np.asarray(usable_episodes(rs.index, rs.counter, trainer.tape_len))
    assert not ok[partial].any() and ok[filled & ~partial].all()
    used = np.concatenate([pairs.a[pairs.usable], pairs.b[pairs.usable]])
    assert pairs.usable.any() and (rs.index.start[used] >= 0).all()
