"""Evaluate a run's checkpoint with the deterministic policy: `python -m imap_jax eval RUN=<dir>`.

    python -m imap_jax eval RUN=runs/halfcheetah_2x3_imap_20261213_170000 EPISODES=10
    make eval RUN=runs/... EPISODES=10

The deterministic policy takes the Gaussian mean (clipped to the action bounds, as in training)
or the argmax over available actions; a recurrent actor (ACTOR=gru) carries its hidden state
through the episode, from zeros at the first step. Each seed of the checkpoint plays `EPISODES`
episodes in parallel envs; an episode's score is the env's `episode_return` (the total true reward, whatever
reward the agents were trained on) and, where the env reports it (the combat grid), `won`.
Prints per-seed and overall mean return and win rate, and writes them to `<run dir>/eval.json`.

Videos (`VIDEO=<file.gif|file.mp4>`): one deterministic episode of seed 0. MaMuJoCo tasks are
rendered off screen with `mujoco.Renderer` (`envs.mamujoco.render`: the tracking camera, the
episode's return written on the frames, `VIDEO_SIZE=320x240`); `MUJOCO_GL=egl` is used on Linux
unless set. Combat scenarios are drawn with `envs.combat.render`, and are rendered to
`<run dir>/episode.gif` even without `VIDEO=` (`RENDER=` is the older name of the key). Drawing
and videos need matplotlib / pillow (`pip install -e '.[experiments]'`); without them the scores
are still written, and the line in place of the video names the extra.
"""
from __future__ import annotations

import json
import os
import platform
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional

import jax
import jax.numpy as jnp
import numpy as np

from envs.core import ACTION_BOUND
from imap_jax.checkpoint import CKPT_DIR, Checkpointer, ResumeError, config_of, write_json_atomic
from imap_jax.keys import ConfigError, key_value, missing_extra

DEFAULT_EPISODES = 10
EVAL_FILE = "eval.json"   # `eval` writes its result here too, in the run folder
WON_KEY = "won"
# the pip package of each optional module that drawing and videos import (the experiments extra)
PACKAGES = {"matplotlib": "matplotlib", "PIL": "pillow", "imageio": "imageio"}
COMBAT_FRAME_MS = 120
USAGE = ("usage: python -m imap_jax eval RUN=<run dir> [EPISODES=10] [SEED=0] [STEP=<iteration>] "
         "[VIDEO=<file.gif|.mp4>] [VIDEO_SIZE=320x240]")
KEYS = ("run", "episodes", "seed", "step", "render", "video", "video_size")
DEFAULT_VIDEO_SIZE = (320, 240)
VIDEO_SUFFIXES = (".gif", ".mp4")


def deterministic_action(policy, actor_params, carry, obs, avail, first):
    """One env's agents: `carry [N, H] | (), obs [N, O], avail [N, K], first [] -> (carry, action)`,
    the action `[N]` int32 or `[N, A]` float (clipped to the action bounds)."""
    carry, action = policy.mode_step(actor_params, carry, obs, avail, first)
    if policy.discrete:
        return carry, action
    return carry, jnp.clip(action, -ACTION_BOUND, ACTION_BOUND)


def make_evaluator(env, policy, episodes: int):
    """`evaluate(actor_params, key) -> {"return": [episodes], "won": [episodes] (if reported)}`.

    `episodes` envs play one episode each (at most `env.episode_length` steps); the metrics of
    each env's first finished episode are kept. Pure; vmap it over seeds."""

    def evaluate(actor_params, key):
        states = jax.vmap(env.reset)(jax.random.split(key, episodes))
        act = jax.vmap(lambda c, o, a, f: deterministic_action(policy, actor_params, c, o, a, f))
        keep = {k: v for k, v in states.metrics.items() if k in ("episode_return", WON_KEY)}
        init = (states, policy.initial_carry(episodes), jnp.ones((episodes,), bool),
                jnp.zeros((episodes,), bool), jax.tree_util.tree_map(jnp.zeros_like, keep))

        def step(carry, _):
            es, actor_carry, first, finished, record = carry
            actor_carry, action = act(actor_carry, es.obs, es.avail_actions, first)
            ns = jax.vmap(env.step)(es, action)
            ended = jnp.logical_and(ns.done, jnp.logical_not(finished))
            record = {k: jnp.where(ended, ns.metrics[k], v) for k, v in record.items()}
            return (ns, actor_carry, ns.done, jnp.logical_or(finished, ns.done), record), None

        (_, _, _, _, record), _ = jax.lax.scan(step, init, None, length=env.episode_length)
        out = {"return": record["episode_return"]}
        if WON_KEY in record:
            out[WON_KEY] = record[WON_KEY]
        return out

    return evaluate


def load_checkpoint(run_dir: Path, step: Optional[int] = None):
    """`-> (config, trainer, TrainState with a leading seed axis, iteration)` of a run dir."""
    from imap_jax.train import Trainer, older_layouts

    config = config_of(run_dir)
    trainer = Trainer(config)
    keys = jax.random.split(jax.random.PRNGKey(config.seed), config.seeds)
    shapes = jax.eval_shape(jax.vmap(trainer.init), keys)
    like = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), shapes)
    ckpt = Checkpointer(Path(run_dir) / CKPT_DIR)
    try:
        step = ckpt.latest_step() if step is None else step
        if step is None:
            raise ResumeError(f"{run_dir} has no checkpoint to evaluate.")
        state, _ = ckpt.restore(step, like, older_layouts(like))
    finally:
        ckpt.close()
    state = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(like), jax.tree_util.tree_leaves(state))
    return config, trainer, state, int(step)


def evaluate_params(trainer, actor_params, episodes: int, seed: int = 0) -> Dict[str, np.ndarray]:
    """Deterministic-policy scores of every seed's actor: `{"return": [S, episodes], ...}`."""
    evaluator = make_evaluator(trainer.env, trainer.policy, episodes)
    num_seeds = jax.tree_util.tree_leaves(actor_params)[0].shape[0]
    keys = jax.random.split(jax.random.PRNGKey(seed), num_seeds)
    return jax.device_get(jax.jit(jax.vmap(evaluator))(actor_params, keys))


def summarize(scores: Dict[str, np.ndarray]) -> Dict[str, Any]:
    """Per-seed and overall means (win rate in %)."""
    out: Dict[str, Any] = {
        "return_per_seed": [float(x) for x in np.mean(scores["return"], axis=1)],
        "mean_return": float(np.mean(scores["return"])),
    }
    if WON_KEY in scores:
        out["win_rate_per_seed"] = [float(100 * x) for x in np.mean(scores[WON_KEY], axis=1)]
        out["win_rate"] = float(100 * np.mean(scores[WON_KEY]))
    return out


def _frame(internal, won) -> Dict[str, Any]:
    """The per-step picture `envs.combat.render.draw` reads (units, attacks, step, outcome)."""
    u = internal.units
    return {"pos": np.asarray(u.pos), "health": np.asarray(u.health), "shield": np.asarray(u.shield),
            "utype": np.asarray(u.utype), "fired": np.asarray(internal.fired),
            "target": np.asarray(internal.target), "steps": int(internal.steps), "won": bool(won)}


def render_episode(trainer, actor_params, path: Path, seed: int = 0) -> Optional[str]:
    """Render one deterministic episode of a combat scenario to `path` (.gif) with
    `envs.combat.render`'s drawing; returns what was written, or why nothing was."""
    if trainer.config.family != "combat":
        return None
    try:
        import matplotlib
        import PIL  # noqa: F401  (the frames and the GIF)
    except ImportError as err:
        return f"no rendering: {_missing('drawing a combat episode', err)}."
    from envs.combat import render

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    env, policy = trainer.env, trainer.policy

    @jax.jit
    def step(state, actor_carry, first):
        actor_carry, actions = deterministic_action(policy, actor_params, actor_carry, state.obs,
                                                    state.avail_actions, first)
        internal, won, terminated = env.advance(state.internal, actions)   # no auto-reset
        return env.step(state, actions), actor_carry, internal, won, terminated

    state = jax.jit(env.reset)(jax.random.PRNGKey(seed))
    actor_carry = jax.tree_util.tree_map(lambda x: x[0], policy.initial_carry(1))
    first = jnp.asarray(True)
    frames = [_frame(state.internal, False)]
    for _ in range(env.episode_length):
        state, actor_carry, internal, won, terminated = step(state, actor_carry, first)
        first = jnp.asarray(False)
        frames.append(_frame(internal, won))
        if bool(terminated):
            break
    images = []
    for f in frames:
        fig, ax = plt.subplots(figsize=(3.6, 3.9), dpi=90)
        render.draw(ax, env, f)
        render.legend(ax, env)
        fig.tight_layout()
        images.append(render.to_image(fig))
        plt.close(fig)
    path = Path(path)
    from envs.mamujoco.render import write_video   # .gif (Pillow) or .mp4 (imageio-ffmpeg)

    write_video(path, images, fps=1000.0 / COMBAT_FRAME_MS)
    outcome = "won" if frames[-1]["won"] else "not won"
    return f"rendered {len(frames) - 1} steps ({outcome}) to {path}"


def _missing(feature: str, err: ImportError) -> str:
    """The one line naming the extra that brings the module `err` missed."""
    module = (err.name or "").split(".")[0]
    return missing_extra(feature, PACKAGES.get(module, module or "an optional package"))


def play_episode(env, policy, actor_params, key):
    """One deterministic episode of one env in one scan of `env.episode_length` steps:
    `-> {"qpos": [T, nq], "qvel": [T, nv], "done": [T], "return": [T]}`; row t holds the
    physical state before step t and whether step t ended the episode (with its return)."""

    def step(carry, _):
        state, actor_carry, first = carry
        actor_carry, action = deterministic_action(policy, actor_params, actor_carry, state.obs,
                                                   state.avail_actions, first)
        nxt = env.step(state, action)
        row = {"qpos": state.internal.qpos, "qvel": state.internal.qvel, "done": nxt.done,
               "return": nxt.metrics["episode_return"]}
        return (nxt, actor_carry, jnp.asarray(False)), row

    init = (env.reset(key), jax.tree_util.tree_map(lambda x: x[0], policy.initial_carry(1)),
            jnp.asarray(True))
    _, rows = jax.lax.scan(step, init, None, length=env.episode_length)
    return rows


def render_mujoco_episode(trainer, actor_params, path: Path, seed: int = 0,
                          size=DEFAULT_VIDEO_SIZE) -> str:
    """Render one deterministic MaMuJoCo episode to `path` (.gif / .mp4); returns what was
    written. Raises `envs.mamujoco.render.NoGLError` where no OpenGL context can be made."""
    from envs.mamujoco import render

    env = trainer.env
    rows = jax.device_get(jax.jit(lambda k: play_episode(env, trainer.policy, actor_params, k))(
        jax.random.PRNGKey(seed)))
    done = np.nonzero(rows["done"])[0]
    steps = int(done[0]) + 1 if len(done) else env.episode_length
    episode_return = float(rows["return"][steps - 1])
    stride = render.frame_stride(env)
    frames = render.render_frames(env, rows["qpos"][:steps:stride], rows["qvel"][:steps:stride], *size)
    frames = render.caption(frames, f"{env.name} {trainer.config.algo}  return {episode_return:.1f}")
    render.write_video(path, frames, render.frames_per_second(env))
    return (f"rendered {steps} steps ({len(frames)} frames at {render.frames_per_second(env):.0f} fps, "
            f"return {episode_return:.1f}) to {path}")


def _video_size(text: str):
    try:
        width, height = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"VIDEO_SIZE={text} is not WIDTHxHEIGHT, e.g. VIDEO_SIZE=320x240.") from None
    if width < 16 or height < 16:
        raise ValueError(f"VIDEO_SIZE={text} is too small; give at least 16x16.")
    return width, height


def render_video(trainer, actor_params, path: Path, seed: int = 0, size=DEFAULT_VIDEO_SIZE) -> str:
    """`VIDEO=`: render one episode of any env family that has a renderer; a sentence back."""
    if Path(path).suffix.lower() not in VIDEO_SUFFIXES:
        raise ValueError(f"VIDEO={path} must end in .gif or .mp4.")
    if trainer.config.family == "combat":
        return render_episode(trainer, actor_params, path, seed)
    if not hasattr(trainer.env, "model"):
        return f"no video: {trainer.config.env} has no renderer (MaMuJoCo tasks and combat scenarios do)."
    return render_mujoco_episode(trainer, actor_params, path, seed, size)


def _parse(args: List[str]) -> Dict[str, str]:
    try:
        out = dict(key_value(arg) for arg in args)
    except ConfigError as err:
        raise ValueError(f"{err} {USAGE}") from None
    unknown = set(out) - set(KEYS)
    if unknown:
        raise ValueError(f"unknown key(s) {', '.join(sorted(k.upper() for k in unknown))}. {USAGE}")
    if "run" not in out:
        raise ValueError(f"RUN=<run dir> is required. {USAGE}")
    if "render" in out:   # the older name of VIDEO
        out.setdefault("video", out.pop("render"))
    return out


def main(args: List[str]) -> int:
    try:
        opts = _parse(args)
        if "video" in opts and platform.system() == "Linux":
            os.environ.setdefault("MUJOCO_GL", "egl")   # read at `import mujoco`: before the env
        size = _video_size(opts["video_size"]) if "video_size" in opts else DEFAULT_VIDEO_SIZE
        if "video" in opts and Path(opts["video"]).suffix.lower() not in VIDEO_SUFFIXES:
            raise ValueError(f"VIDEO={opts['video']} must end in .gif or .mp4.")
        run_dir = Path(opts["run"])
        episodes = int(float(opts.get("episodes", DEFAULT_EPISODES)))
        if episodes < 1:
            raise ValueError("EPISODES must be at least 1.")
        step = int(opts["step"]) if "step" in opts else None
        config, trainer, state, step = load_checkpoint(run_dir, step)
    except (ValueError, ResumeError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    scores = evaluate_params(trainer, state.params.actor, episodes, int(opts.get("seed", 0)))
    result = {"run": str(run_dir), "env": config.env, "algo": config.algo, "iteration": step,
              "episodes_per_seed": episodes, **summarize(scores)}
    first_actor = jax.tree_util.tree_map(lambda x: x[0], state.params.actor)
    if "video" in opts:
        from envs.mamujoco.render import NoGLError

        try:
            result["video"] = render_video(trainer, first_actor, Path(opts["video"]), 0, size)
        except (NoGLError, ValueError, ImportError) as err:
            print(json.dumps(result, indent=2))
            why = _missing(f"VIDEO={opts['video']}", err) if isinstance(err, ImportError) else err
            print(f"error: no video written: {why}", file=sys.stderr)
            return 2
    elif config.family == "combat":
        result["video"] = render_episode(trainer, first_actor, run_dir / "episode.gif")
    write_json_atomic(run_dir / EVAL_FILE, result)   # the last evaluation, beside its run
    print(json.dumps(result, indent=2))
    return 0
