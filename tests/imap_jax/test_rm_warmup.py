"""RM_WARMUP: PPO reads the env's sparse reward until the reward model has been trained on that
many labelled pairs, then the model's implicit rewards (docs/trainer.md, "Before the first
preference"). Small jitted chunks on the two-agent continuous toy."""
import jax
import numpy as np
import pytest

from imap_jax.config import ConfigError, parse_overrides
from imap_jax.train import Trainer

ITERS = 3
BASE = ["ENV=toy_continuous", f"TOTAL_STEPS={ITERS * 64}", "NUM_ENVS=4", "ROLLOUT_LEN=16",
        "MINIBATCH_SIZE=32", "EPOCHS=2", "HIDDEN=16", "RM_HIDDEN=16", "RM_STEPS=2", "RM_PAIRS=4",
        "ENV_EPISODE_LENGTH=8"]


def _run(*overrides):
    """`ITERS` fused iterations from seed 0: `-> (initial state, final state, metrics [ITERS])`."""
    trainer = Trainer(parse_overrides(BASE + list(overrides)))
    state0 = trainer.init(jax.random.PRNGKey(0))
    state, metrics = jax.jit(lambda s: trainer.chunk(s, ITERS))(state0)
    return state0, jax.device_get(state), jax.device_get(metrics)


def _leaves_close(a, b):
    return all(np.allclose(x, y, atol=1e-6) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


@pytest.fixture(scope="module")
def sparse_run():
    return _run("ALGO=sparse_mappo")


def test_imap_held_in_warm_up_trains_exactly_as_sparse_mappo(sparse_run):
    """Never ready (RM_WARMUP above any count): every actor's advantage and the critic's target are
    SparseMAPPO's, so from the same seed the actor and critic come out the same, while the reward
    model itself still learns from the labels it gets."""
    _, sparse_state, _ = sparse_run
    state0, state, metrics = _run("ALGO=imap", "RM_WARMUP=1000000")
    assert (metrics["rm/valid_pairs"] > 0).any() and (metrics["rm/ready"] == 0).all()
    assert _leaves_close(state.params.actor, sparse_state.params.actor)
    assert _leaves_close(state.params.critic, sparse_state.params.critic)
    assert not _leaves_close(state0.rm_state.params.q, state.rm_state.params.q)


def test_warm_up_ends_with_the_first_labels_and_then_imap_leaves_sparse_mappo(sparse_run):
    """RM_WARMUP=1: `rm/labelled` counts every labelled pair the reward-model steps were given
    (RM_STEPS x the per-step mean `rm/valid_pairs`), `rm/ready` turns on with the first of them,
    and the update then differs from SparseMAPPO's."""
    _, sparse_state, _ = sparse_run
    _, state, metrics = _run("ALGO=imap", "RM_WARMUP=1")
    np.testing.assert_allclose(metrics["rm/labelled"], np.cumsum(2 * metrics["rm/valid_pairs"]), atol=1e-4)
    np.testing.assert_array_equal(metrics["rm/ready"], (metrics["rm/labelled"] >= 1).astype(np.float32))
    assert metrics["rm/ready"][-1] == 1.0 and float(state.pref.labelled) == metrics["rm/labelled"][-1]
    assert not _leaves_close(state.params.actor, sparse_state.params.actor)


def test_rm_warmup_is_checked_before_compiling():
    with pytest.raises(ConfigError, match="RM_WARMUP=-1"):
        parse_overrides(BASE + ["RM_WARMUP=-1"])
    for algo in ("sparse_mappo", "online_ipl"):   # no preference-trained reward / no PPO loss
        with pytest.raises(ConfigError, match="RM_WARMUP=5"):
            Trainer(parse_overrides(BASE + [f"ALGO={algo}", "RM_WARMUP=5"]))
