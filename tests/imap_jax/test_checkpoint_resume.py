"""Runs you can trust, on the toy tasks: a killed and resumed run equals a straight one bitwise,
the same seed and config give the same numbers, a NaN update is caught in the compiled step and
stops the run with the last good checkpoint kept, TensorBoard events are written, `eval` loads a
checkpoint and plays the deterministic policy, and the CLI resumes."""
import json

import jax
import numpy as np
import pytest

from imap_jax import cli, evaluate, host
from imap_jax.checkpoint import Checkpointer
from imap_jax.config import parse_overrides
from imap_jax.train import Trainer

TINY = ["NUM_ENVS=4", "ROLLOUT_LEN=16", "MINIBATCH_SIZE=32", "EPOCHS=2", "HIDDEN=16", "RM_HIDDEN=16",
        "RM_STEPS=2", "RM_PAIRS=4", "ENV_EPISODE_LENGTH=8", "CHUNK_ITERS=2", "CKPT_EVERY=2",
        "CKPT_KEEP=2", "SEEDS=2"]
ALG1 = ["PREF_BUFFER=16", "STAGGER=true"]   # the preference buffer P and staggering resume bitwise too
ITERS = 4
STEPS_PER_ITER = 64
KILL_AT = 2


class Killed(Exception):
    """Stands in for the process dying right after a checkpoint."""


def _kill_after(iteration):
    def on_chunk(state, done):
        if done >= iteration:
            raise Killed

    return on_chunk


def _rows(run_dir):
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    for row in rows:
        row.pop("time_s")
    return rows


def _latest(run_dir, like):
    ckpt = Checkpointer(run_dir / "checkpoints")
    state, meta = ckpt.restore_latest(like)
    ckpt.close()
    return state, meta


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A straight 4-iteration run, and a run killed after 2 iterations then resumed to 4."""
    root = tmp_path_factory.mktemp("runs")
    cfg = parse_overrides(["ENV=toy_continuous", "ALGO=imap", f"TOTAL_STEPS={ITERS * STEPS_PER_ITER}",
                           f"OUT_DIR={root}"] + TINY + ALG1)
    straight, killed = root / "straight", root / "killed"
    runner = host.Runner(cfg)                     # one set of compiled chunks for all three runs
    host.run(cfg, straight, progress=False, runner=runner)
    with pytest.raises(Killed):
        host.run(cfg, killed, progress=False, on_chunk=_kill_after(KILL_AT), runner=runner)
    before_resume = _rows(killed)
    resumed_summary = host.run(host.config_of(killed), killed, progress=False, resume=True, runner=runner)
    like = jax.eval_shape(jax.vmap(Trainer(cfg).init), jax.random.split(jax.random.PRNGKey(0), 2))
    like = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), like)
    return cfg, straight, killed, before_resume, resumed_summary, like, runner


def test_resume_after_kill_equals_straight_run_bitwise(runs):
    cfg, straight, killed, before, summary, like, _ = runs
    assert [r["iteration"] for r in before] == [1, 2]
    a, meta_a = _latest(straight, like)
    b, meta_b = _latest(killed, like)
    assert meta_a["iteration"] == meta_b["iteration"] == ITERS
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x, y)          # params, optimiser, reward model, envs, keys
    np.testing.assert_array_equal(b.iteration, [ITERS, ITERS])
    assert (b.pref.buffer.count > 0).all()           # P is in the checkpoint, with pairs in it
    assert _rows(straight) == _rows(killed)          # appended, no duplicated or missing lines
    assert [r["iteration"] for r in _rows(killed)] == list(range(1, ITERS + 1))
    assert summary["iterations"] == ITERS
    ckpt = Checkpointer(killed / "checkpoints", keep=2)
    assert ckpt.steps() == (2, 4)                    # CKPT_EVERY=2, CKPT_KEEP=2
    ckpt.close()


def test_a_run_folder_of_the_older_state_layout_resumes_bitwise(runs, tmp_path):
    """A checkpoint written before the preference stage held P and the warm-up count in
    TrainState slots of their own (`train.TrainStateV1`): today's layout alone refuses it, the
    resume reads it through `train.older_layouts` and ends equal to the straight run."""
    from imap_jax.checkpoint import ResumeError
    from imap_jax.train import TrainStateV1, older_layouts

    cfg, straight, killed, _, _, like, runner = runs
    old = tmp_path / "old"
    (old / "checkpoints").mkdir(parents=True)
    (old / "config.json").write_text((killed / "config.json").read_text())
    lines = (killed / "metrics.jsonl").read_text().splitlines(keepends=True)
    (old / "metrics.jsonl").write_text("".join(lines[:KILL_AT]))
    source = Checkpointer(killed / "checkpoints")
    state, meta = source.restore(KILL_AT, like)
    source.close()
    legacy = older_layouts(state)[0]
    assert isinstance(legacy, TrainStateV1) and legacy.labelled == ()
    ckpt = Checkpointer(old / "checkpoints")
    ckpt.save(KILL_AT, legacy, meta)
    with pytest.raises(ResumeError, match="another structure"):
        ckpt.restore(KILL_AT, like)
    ckpt.close()
    host.run(host.config_of(old), old, progress=False, resume=True, runner=runner)
    a, _ = _latest(straight, like)
    b, _ = _latest(old, like)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert _rows(old) == _rows(straight)


def test_same_seed_and_config_give_the_same_numbers(runs):
    """Two independent runs of one config: identical metric lines (the killed run's first two)."""
    _, straight, _, before, _, _, _ = runs
    assert _rows(straight)[:KILL_AT] == before
    assert all(r["finite"] == 1.0 for r in before)
    assert before[0]["ppo/actor_loss"] is not None and before[-1]["rm/pref_loss"] is not None


def test_tensorboard_events_are_written(runs):
    _, straight, _, _, _, _, _ = runs
    events = list((straight / "tb").glob("events.out.tfevents.*"))
    assert events and b"ppo/actor_loss" in events[0].read_bytes()


def test_eval_loads_the_checkpoint_and_plays_the_deterministic_policy(runs, capsys):
    cfg, straight, _, _, _, _, _ = runs
    _, trainer, state, step = evaluate.load_checkpoint(straight)
    assert step == ITERS
    scores = evaluate.evaluate_params(trainer, state.params.actor, episodes=3)
    assert scores["return"].shape == (2, 3) and np.all(scores["return"] < 0)   # toy returns are -|error|
    again = evaluate.evaluate_params(trainer, state.params.actor, episodes=3)
    np.testing.assert_array_equal(scores["return"], again["return"])           # deterministic
    assert cli.main(["eval", f"RUN={straight}", "EPISODES=3"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["iteration"] == ITERS and len(out["return_per_seed"]) == 2
    np.testing.assert_allclose(out["mean_return"], scores["return"].mean(), rtol=1e-6)
    assert json.loads((straight / evaluate.EVAL_FILE).read_text()) == out   # kept beside the run
    assert cli.main(["eval", f"RUN={straight / 'nope'}"]) == 2


def test_cli_resume_of_a_finished_run_keeps_its_lines(runs, capsys):
    _, straight, _, _, _, _, _ = runs
    lines = _rows(straight)
    assert cli.main(["train", f"RESUME={straight}"]) == 0
    assert _rows(straight) == lines
    assert cli.main(["train", f"RESUME={straight}", "LR=1"]) == 2


def test_nan_update_is_rejected_in_jit_and_stops_with_the_last_good_checkpoint(tmp_path, monkeypatch):
    """From iteration 3 on the update's parameters and actor loss are poisoned with NaN (in the
    unguarded body `Trainer._learn`, so the guard of `Trainer.learn` sees the poison)."""
    poison_from = 2   # state.iteration before the update, so the bad update is iteration 3
    original = Trainer._learn

    def poisoned_learn(self, state, *args):
        new_state, metrics = original(self, state, *args)
        bad = state.iteration >= poison_from
        nan_if_bad = lambda x: jax.numpy.where(bad, jax.numpy.nan, x)  # noqa: E731
        params = new_state.params._replace(actor=jax.tree_util.tree_map(nan_if_bad, new_state.params.actor))
        metrics = dict(metrics, **{"ppo/actor_loss": nan_if_bad(metrics["ppo/actor_loss"])})
        return new_state._replace(params=params), metrics

    monkeypatch.setattr(Trainer, "_learn", poisoned_learn)
    cfg = parse_overrides(["ENV=toy_discrete", "ALGO=sparse_mappo", f"TOTAL_STEPS={ITERS * STEPS_PER_ITER}",
                           ] + TINY[:-3] + ["CHUNK_ITERS=1", "CKPT_EVERY=1", "SEEDS=1"])
    with pytest.raises(host.NonFiniteLoss, match=r"iteration 3 .*ppo/actor_loss=nan") as err:
        host.run(cfg, tmp_path, progress=False)
    assert "last good checkpoint" in str(err.value) and str(tmp_path / "checkpoints" / "2") in str(err.value)
    rows = _rows(tmp_path)
    assert [r["finite"] for r in rows] == [1.0, 1.0, 0.0]
    ckpt = Checkpointer(tmp_path / "checkpoints")
    assert ckpt.latest_step() == 2
    like = jax.tree_util.tree_map(
        lambda s: np.zeros(s.shape, s.dtype),
        jax.eval_shape(jax.vmap(Trainer(cfg).init), jax.random.split(jax.random.PRNGKey(0), 1)))
    state, _ = ckpt.restore_latest(like)
    ckpt.close()
    assert all(np.isfinite(x).all() for x in jax.tree_util.tree_leaves(state.params))


def test_load_policy_reads_the_exported_actor_and_acts_like_the_trained_state(runs):
    """`imap_jax.load_policy`: the small actor file written at each checkpoint, deterministic
    actions equal to the TrainState's actor, sampled ones with a key, the README's loop."""
    import envs
    import imap_jax
    from imap_jax.checkpoint import ACTOR_FILE

    _, straight, _, _, _, _, _ = runs
    actor_file = straight / ACTOR_FILE
    ckpt_bytes = sum(p.stat().st_size for p in (straight / "checkpoints").rglob("*") if p.is_file())
    assert actor_file.exists() and actor_file.stat().st_size < ckpt_bytes / 4
    _, trainer, state, _ = evaluate.load_checkpoint(straight)
    policy = imap_jax.load_policy(straight, seed=1)
    assert policy.iteration == ITERS and not policy.recurrent and not policy.discrete
    actor = jax.tree_util.tree_map(lambda x: x[1], state.params.actor)
    env = envs.make(policy.env_name, **policy.env_kwargs)
    act, ref = jax.jit(policy), jax.jit(lambda o, a: evaluate.deterministic_action(
        trainer.policy, actor, (), o, a, True)[1])
    s = env.reset(jax.random.PRNGKey(3))
    for _ in range(env.episode_length):                 # the README's example loop
        actions = act(s.obs)
        np.testing.assert_array_equal(actions, ref(s.obs, s.avail_actions))
        s = jax.jit(env.step)(s, actions)
    assert actions.shape == (env.num_agents, env.action_size)
    sampled = jax.jit(policy)(s.obs, key=jax.random.PRNGKey(0))
    assert sampled.shape == actions.shape and not np.allclose(sampled, act(s.obs))
    assert np.all(np.abs(sampled) <= 1.0)
    np.testing.assert_array_equal(sampled, jax.jit(policy)(s.obs, key=jax.random.PRNGKey(0)))
    other = imap_jax.load_policy(straight, seed=0)
    assert not np.allclose(other(s.obs), act(s.obs))    # seeds differ
    with pytest.raises(ValueError, match="holds 2 seed"):
        imap_jax.load_policy(straight, seed=2)
    with pytest.raises(FileNotFoundError, match="config.json"):
        imap_jax.load_policy(straight / "nope")


def test_a_checkpoint_of_another_state_structure_is_refused_in_one_sentence(tmp_path):
    """A TrainState that gained a field since the checkpoint was written: ResumeError, not
    orbax's tree dump."""
    from typing import Any, NamedTuple

    from imap_jax.checkpoint import ResumeError

    class Before(NamedTuple):
        a: Any
        pref: Any = ()

    class After(NamedTuple):
        a: Any
        pref: Any = ()
        labelled: Any = ()

    Checkpointer(tmp_path).save(1, Before(np.arange(3.0)))
    np.testing.assert_array_equal(Checkpointer(tmp_path).restore(1, Before(np.zeros(3)))[0].a, np.arange(3.0))
    with pytest.raises(ResumeError, match="another structure"):
        Checkpointer(tmp_path).restore(1, After(np.zeros(3)))
