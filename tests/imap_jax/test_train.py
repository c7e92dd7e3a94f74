"""A few jitted training iterations on the toy tasks and on halfcheetah_2x3; variant wiring and
the advantage streams; the host-judge loop equals the fused one and the NaN guard rejects an update
inside the compiled iteration on it; imap_ga == imap with one agent of weight 1; the CLI."""
import json
from typing import Any, Callable, Dict, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fast_compile import compile_fast
from imap_jax import algorithms, cli, host, networks, parallel, preferences
from imap_jax.config import parse_overrides
from imap_jax.train import FINITE_KEY, Trainer, make_train

TINY = ["NUM_ENVS=4", "ROLLOUT_LEN=16", "MINIBATCH_SIZE=32", "EPOCHS=2", "HIDDEN=16", "RM_HIDDEN=16",
        "RM_STEPS=2", "RM_PAIRS=4", "ENV_EPISODE_LENGTH=8", "CHUNK_ITERS=2"]
ITERS = 3


def _changed(a, b):
    return any(not np.allclose(x, y) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


ONE_AGENT = ["ENV=toy_continuous", "ENV_NUM_AGENTS=1", f"TOTAL_STEPS={ITERS * 64}"] + TINY


@pytest.fixture(scope="module")
def continuous():
    """IMAP on the one-agent continuous toy, run as collect -> host labels -> learn (the split path)."""
    trainer = Trainer(parse_overrides(ONE_AGENT + ["ALGO=imap"]))
    collect, learn = jax.jit(trainer.collect), jax.jit(trainer.learn)
    state0 = trainer.init(jax.random.PRNGKey(0))
    state, history, first = state0, [], None
    for _ in range(ITERS):
        collected = collect(state)
        first = first or collected
        state, traj, pairs = collected
        feats_a, feats_b, ret_a, ret_b = jax.device_get(preferences.pair_inputs(state.rollout.index, pairs))
        p, valid = jax.vmap(jax.vmap(trainer.judge.fn))(feats_a, feats_b, ret_a, ret_b)  # numpy in
        state, metrics = learn(state, traj, pairs, np.asarray(p), np.asarray(valid))
        history.append(jax.device_get(metrics))
    return trainer, learn, first, state0, state, history


def test_imap_iterations_on_toy_continuous(continuous):
    trainer, _, _, state0, state, history = continuous
    for m in history:
        assert all(np.isfinite(v) for k, v in m.items() if k not in ("train/episode_return", "train/episode_length"))
    assert sum(m["train/episodes"] for m in history) >= 8          # 8-step episodes, 64 steps per iteration
    labelled = [m for m in history if m["rm/valid_pairs"] > 0]
    assert labelled and history[-1]["rm/valid_pairs"] > 0
    # implicit rewards start near 0 (RM_OUT_SCALE), so the first BT loss on labelled pairs is ~log 2
    assert abs(labelled[0]["rm/pref_loss"] - np.log(2.0)) < 0.05, labelled[0]["rm/pref_loss"]
    assert history[-1]["adv/prop42_gap"] < 1e-3                   # exact local delta, linear mixer
    assert _changed(state0.params.actor, state.params.actor)
    assert _changed(state0.rm_state.params.q, state.rm_state.params.q)
    assert _changed(state0.rm_state.params.v, state.rm_state.params.v)
    assert int(state.iteration) == ITERS


def test_host_labels_equal_in_jit_labels(continuous):
    trainer, _, (state, _, pairs), _, _, _ = continuous
    p_jit, valid_jit = jax.jit(trainer.label)(state, pairs)
    feats_a, feats_b, ret_a, ret_b = jax.device_get(preferences.pair_inputs(state.rollout.index, pairs))
    p, valid = jax.vmap(jax.vmap(trainer.judge.fn))(feats_a, feats_b, ret_a, ret_b)
    np.testing.assert_array_equal(p_jit, p)
    np.testing.assert_array_equal(valid_jit, np.logical_and(valid, pairs.usable))


def test_imap_ga_equals_imap_with_one_agent_of_weight_one(continuous):
    """One agent, w_1 = 1, bias 0, reward model untouched (no valid pairs): A_loc = A_tot."""
    trainer, learn, (state, traj, pairs), _, _, _ = continuous
    w = networks.LinearMixer(1, trainer.config.mixer_eps).apply(state.rm_state.params.mixer, None)[0]
    np.testing.assert_allclose(w, [1.0], rtol=1e-6)
    # typed as the fixture's labels, so that its compiled `learn` serves IMAP here
    no_labels = (np.full(pairs.a.shape, 0.5, np.float32), np.zeros(pairs.a.shape, bool))
    outs = []
    for algo in ("imap", "imap_ga"):
        ga_learn = None if algo == "imap" else jax.jit(Trainer(parse_overrides(ONE_AGENT + [f"ALGO={algo}"])).learn)
        new, _ = (ga_learn or learn)(state, traj, pairs, *no_labels)
        assert not _changed(state.rm_state.params, new.rm_state.params)
        outs.append(new.params)
    for x, y in zip(jax.tree_util.tree_leaves(outs[0]), jax.tree_util.tree_leaves(outs[1])):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)


TWO_AGENTS = ["ENV=toy_continuous", "ALGO=imap", "SEEDS=2", f"TOTAL_STEPS={ITERS * 64}"] + TINY


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(jax.device_get(tree))]


class Paths(NamedTuple):
    cfg: Any
    fused: host.Runner
    split: host.Runner
    state0: Any          # the initial TrainState of both seeds (numpy)
    fresh: Callable      # state0 on the device as `host.run` makes it (a new one each call: the runners donate)
    out: Dict[str, Any]  # "fused" / "split": (TrainState, metrics [seeds, ITERS]) after ITERS iterations


@pytest.fixture(scope="module")
def paths():
    """IMAP on the two-agent toy, 2 seeds x ITERS iterations from the same initial state: fused
    (one compiled chunk, the rule judge in jit) and through the host-judge loop (SPLIT_UPDATE=true:
    jitted collect -> the rule judge run on the host -> jitted learn). The states are placed as
    `host.run` places them, so `host.run(..., runner=split)` reuses the compiled pieces."""
    cfg = parse_overrides(TWO_AGENTS)
    fused, split = host.Runner(cfg), host.Runner(cfg.replace(split_update=True))
    assert not fused.trainer.host_judge and split.trainer.host_judge
    sharding = parallel.seed_sharding(host.default_mesh(cfg.seeds))
    split.init = fused.init   # the same init (SPLIT_UPDATE changes no state), compiled once
    fresh = lambda: fused.init(jax.device_put(fused.keys(), sharding))  # noqa: E731  (as host.run does)
    state0 = jax.device_get(fresh())
    out = {name: jax.device_get(runner.run_iterations(fresh(), ITERS))
           for name, runner in (("fused", fused), ("split", split))}
    return Paths(cfg, fused, split, state0, fresh, out)


def test_host_judge_loop_equals_the_fused_iterations(paths):
    """Same keys, same labels (the rule judge on the host gives the in-jit labels): bitwise the
    same TrainState of both seeds after ITERS iterations, and the same metrics (bitwise but for
    the rollout's reward and return means, which XLA sums in another order when it fuses them
    into the rollout of the one-chunk program)."""
    (fused_state, fused_metrics), (split_state, split_metrics) = paths.out["fused"], paths.out["split"]
    assert (fused_state.iteration == ITERS).all() and _changed(paths.state0.params.actor, fused_state.params.actor)
    assert _changed(paths.state0.rm_state.params.q, fused_state.rm_state.params.q)
    assert jax.tree_util.tree_structure(fused_state) == jax.tree_util.tree_structure(split_state)
    for x, y in zip(_leaves(fused_state), _leaves(split_state)):
        np.testing.assert_array_equal(x, y)
    assert set(fused_metrics) == set(split_metrics)
    assert (fused_metrics["rm/valid_pairs"] > 0).all() and (fused_metrics[FINITE_KEY] == 1).all()
    for name in fused_metrics:
        if name in ("train/episode_return", "train/reward_mean", "train/reward_std"):
            np.testing.assert_allclose(fused_metrics[name], split_metrics[name], rtol=1e-6, err_msg=name)
        else:
            np.testing.assert_array_equal(fused_metrics[name], split_metrics[name], err_msg=name)


def test_guard_rejects_a_bad_update_inside_the_compiled_iteration(paths, tmp_path, monkeypatch):
    """A host judge that answers NaN: the jitted `learn` of the host-judge loop returns the state
    it was given, bitwise, with `finite` 0 for both seeds, and the host loop stops with
    NonFiniteLoss naming the iteration and the loss, before any checkpoint."""
    split = paths.split
    collected, traj, pairs = split.collect(paths.fresh())
    # typed as `_host_labels` types them (a weakly typed NaN would compile `learn` again)
    nan, ok = jnp.full(pairs.a.shape, jnp.nan, jnp.float32), jnp.ones(pairs.a.shape, bool)
    before = _leaves(collected)                     # `learn` donates its input state
    state, metrics = jax.device_get(split.learn(collected, traj, pairs, nan, ok))
    assert (metrics[FINITE_KEY] == 0).all() and np.isnan(metrics["rm/pref_loss"]).all()
    for x, y in zip(before, _leaves(state)):       # nothing learned, the iteration not counted
        np.testing.assert_array_equal(x, y)
    monkeypatch.setattr(host, "_host_labels", lambda trainer, state, pairs: (nan, ok))
    with pytest.raises(host.NonFiniteLoss, match=r"iteration 1 \(seeds \[0, 1\]\): .*rm/pref_loss=nan.*"
                                                 r"none written yet"):
        host.run(split.config, tmp_path, progress=False, runner=split)
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["finite"] for r in rows] == [0.0] and not (tmp_path / "checkpoints" / "1").exists()


def test_variants_choose_the_env_reward_and_streams(paths):
    """Every source is a RewardSource; dense/sparse MAPPO read the env's two rewards; IMAP's local
    streams A^loc_i [T, E, N] differ per agent and from A_tot [T, E], are tied to it by Prop 4.2,
    and IMAP-LA gives actor i its own stream where IMAP-GA gives every actor A_tot."""
    dense = Trainer(parse_overrides(["ENV=toy_continuous", "ALGO=dense_mappo"] + TINY))
    sparse = Trainer(parse_overrides(["ENV=toy_continuous", "ALGO=sparse_mappo"] + TINY))
    assert dense.env.reward_mode == "dense" and sparse.env.reward_mode == "sparse"
    assert dense.judge is None and not sparse.source.uses_preferences
    assert all(isinstance(t.source, algorithms.RewardSource) for t in (dense, sparse, paths.split.trainer))

    imap, ga = paths.split.trainer, Trainer(paths.cfg.replace(algo="imap_ga"))
    seed0 = lambda tree: jax.tree_util.tree_map(lambda x: np.asarray(x)[0], jax.device_get(tree))  # noqa: E731
    _, traj, _ = seed0(paths.split.collect(paths.fresh()))
    state = seed0(paths.state0)
    rm_state = seed0(paths.out["fused"][0].rm_state)   # after ITERS reward-model updates: r_i not ~0

    def streams(t):
        adv = t.advantages(state.params.critic, state.value_norm, traj, t.source.rewards(rm_state, traj))
        return adv, t.agent_advantages(adv)

    (adv, local), (_, glob) = jax.device_get(jax.jit(lambda: (streams(imap), streams(ga)))())
    steps, num_envs, agents = paths.cfg.rollout_len, paths.cfg.num_envs, imap.env.num_agents
    assert adv.adv_tot.shape == adv.value.shape == adv.returns.shape == (steps, num_envs)
    assert adv.adv_local.shape == (steps, num_envs, agents) == local.shape == glob.shape
    np.testing.assert_array_equal(local, adv.adv_local)                                   # IMAP-LA
    np.testing.assert_array_equal(glob, np.broadcast_to(adv.adv_tot[..., None], glob.shape))  # IMAP-GA
    assert np.abs(adv.adv_local[..., 0] - adv.adv_local[..., 1]).mean() > 1e-4            # per agent
    assert np.abs(adv.adv_local[..., 0] - adv.adv_tot).mean() > 1e-4
    assert adv.checks["adv/prop42_gap"] < 1e-3 and adv.checks["rm/decomp_gap"] < 1e-3


def test_halfcheetah_vmapped_seeds(tmp_path):
    cfg = parse_overrides(["ENV=halfcheetah_2x3", "ALGO=imap", "SEEDS=2", "NUM_ENVS=2", "ROLLOUT_LEN=16",
                           "MINIBATCH_SIZE=16", "EPOCHS=1", "HIDDEN=16", "RM_HIDDEN=16", "RM_STEPS=1",
                           "RM_PAIRS=2", "ENV_EPISODE_LENGTH=16", "TOTAL_STEPS=64"])
    keys = jax.random.split(jax.random.PRNGKey(0), cfg.seeds)
    state, metrics = compile_fast(jax.vmap(make_train(cfg)), keys)(keys)   # a tiny run: compile time counts
    metrics = jax.device_get(metrics)
    assert metrics["train/episodes"].shape == (2, 2)
    assert (metrics["train/episodes"] == 2).all()                 # 2 envs x one 16-step episode per iteration
    assert np.isfinite(metrics["train/episode_return"]).all()
    assert (metrics["rm/valid_pairs"][:, 1] > 0).all()
    assert metrics["adv/prop42_gap"].max() < 1e-2
    assert not np.allclose(metrics["train/episode_return"][0], metrics["train/episode_return"][1])
    _check_loaded_mamujoco_policy(cfg, state, tmp_path)


def test_cli_train_imap_hyper_mixer_per_agent_params_on_toy_discrete(tmp_path, capsys):
    args = ["train", "ENV=toy_discrete", "ALGO=imap", "MIXER=hyper", "SHARE_PARAMS=false", "TIES=half",
            f"OUT_DIR={tmp_path}", "TOTAL_STEPS=192"] + TINY + ["CHUNK_ITERS=3"]
    assert cli.main(args) == 0
    run_dir = next(tmp_path.iterdir())
    lines = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [x["iteration"] for x in lines] == [1, 2, 3]
    assert all(x["rm/valid_pairs"] > 0 and np.isfinite(x["ppo/actor_loss"]) for x in lines)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["iterations"] == 3 and summary["env_steps_per_seed"] == 192
    assert summary["final_return"] is not None
    labels = summary["labels"]   # labelled from the first iteration; a rule judge: no judge sums
    assert labels["first_labelled_iteration"] == [1] and "judge" not in labels
    assert labels["valid_pairs_mean"] == [pytest.approx(np.mean([x["rm/valid_pairs"] for x in lines]))]
    # per-agent parameters: a leading agent axis on every actor weight
    trainer = Trainer(parse_overrides(args[1:]))
    shapes = jax.eval_shape(trainer.init, jax.random.PRNGKey(0))
    assert jax.tree_util.tree_leaves(shapes.params.actor)[0].shape[0] == 2
    _check_loaded_discrete_policy(run_dir)
    assert cli.main(["train", "MINIBATCH_SIZE=7"]) == 2
    assert "does not divide" in capsys.readouterr().err


def _check_loaded_discrete_policy(run_dir):
    """`imap_jax.load_policy` on a discrete run with per-agent actors: the argmax over available
    actions of the checkpointed TrainState's actor, and it refuses to act without the mask."""
    import imap_jax
    from imap_jax import evaluate

    _, trainer, state, _ = evaluate.load_checkpoint(run_dir)
    actor = jax.tree_util.tree_map(lambda x: x[0], state.params.actor)
    policy = imap_jax.load_policy(run_dir)
    assert policy.discrete and policy.iteration == 3
    s = jax.vmap(trainer.env.reset)(jax.random.split(jax.random.PRNGKey(1), 6))
    act = jax.jit(jax.vmap(policy))
    ref = jax.vmap(lambda o, a: evaluate.deterministic_action(trainer.policy, actor, (), o, a, True)[1])
    np.testing.assert_array_equal(act(s.obs, s.avail_actions), ref(s.obs, s.avail_actions))
    with pytest.raises(TypeError, match="avail_actions"):
        policy(s.obs[0])


def _check_loaded_mamujoco_policy(cfg, state, run_dir):
    """The exported actor of a trained halfcheetah state, loaded back: the same deterministic
    actions as the TrainState's actor (mean clipped to [-1, 1])."""
    import envs
    import imap_jax
    from imap_jax import evaluate
    from imap_jax.checkpoint import save_actor, write_json_atomic

    write_json_atomic(run_dir / "config.json", cfg.to_dict())
    save_actor(run_dir, state.params.actor, 4)
    policy = imap_jax.load_policy(run_dir, seed=1)
    trainer = Trainer(cfg)
    actor = jax.tree_util.tree_map(lambda x: x[1], state.params.actor)
    env = envs.make(policy.env_name, **policy.env_kwargs)
    s = jax.jit(env.reset)(jax.random.PRNGKey(0))
    mean = trainer.policy.mode_step(actor, (), s.obs, s.avail_actions, True)[1]
    np.testing.assert_array_equal(jax.jit(policy)(s.obs), np.clip(mean, -1.0, 1.0))
    assert policy(s.obs).shape == (2, 3)
    _check_video(trainer, actor, run_dir / "cheetah.gif")


def _check_video(trainer, actor, path):
    """`make eval VIDEO=`'s MaMuJoCo path: the deterministic episode's qpos/qvel from
    `state.internal`, rendered off screen (skipped only without an OpenGL context)."""
    from PIL import Image, ImageSequence

    from envs.mamujoco.render import NoGLError
    from imap_jax import evaluate

    try:
        message = evaluate.render_mujoco_episode(trainer, actor, path, size=(64, 48))
    except NoGLError as err:
        pytest.skip(f"policy checked; no video: {err}")
    frames = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(Image.open(path))]
    assert "rendered 16 steps (16 frames at 20 fps, return" in message
    assert len(frames) == 16 and frames[0].shape == (48, 64, 3)
    assert np.abs(frames[-1].astype(int) - frames[0].astype(int)).mean() > 1.0
