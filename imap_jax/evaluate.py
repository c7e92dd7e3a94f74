"""Evaluate a run's checkpoint with the deterministic policy: `python -m imap_jax eval RUN=<dir>`.

    python -m imap_jax eval RUN=runs/halfcheetah_2x3_imap_20261213_170000 EPISODES=10
    make eval RUN=runs/... EPISODES=10

The deterministic policy takes the Gaussian mean (clipped to the action bounds, as in training)
or the argmax over available actions; a recurrent actor (ACTOR=gru) carries its hidden state
through the episode, from zeros at the first step. Each seed of the checkpoint plays `EPISODES`
episodes in parallel envs; an episode's score is the env's `episode_return` (the total true reward, whatever
reward the agents were trained on) and, where the env reports it (the combat grid), `won`.
Prints per-seed and overall mean return and win rate. For combat scenarios it also renders one
episode of seed 0 to `<run dir>/episode.gif` (or `RENDER=<path.gif>`) with the drawing of
`envs.combat.render`.
"""
from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional

import jax
import jax.numpy as jnp
import numpy as np

from imap_jax.checkpoint import Checkpointer
from imap_jax.rollout import ACTION_BOUND

DEFAULT_EPISODES = 10
WON_KEY = "won"
RENDER_MODULE = "envs.combat.render"
USAGE = "usage: python -m imap_jax eval RUN=<run dir> [EPISODES=10] [SEED=0] [STEP=<iteration>] [RENDER=<file>]"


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
    from imap_jax.host import CKPT_DIR, ResumeError, config_of
    from imap_jax.train import Trainer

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
        state, _ = ckpt.restore(step, like)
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
        render = importlib.import_module(RENDER_MODULE)
    except ImportError:
        return f"no rendering: {RENDER_MODULE} is not available in this checkout."
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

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
        images.append(Image.fromarray(render.to_image(fig)))
        plt.close(fig)
    path = Path(path)
    images[0].save(path, save_all=True, append_images=images[1:], duration=120, loop=0)
    outcome = "won" if frames[-1]["won"] else "not won"
    return f"rendered {len(frames) - 1} steps ({outcome}) to {path}"


def _parse(args: List[str]) -> Dict[str, str]:
    out = {}
    for arg in args:
        if "=" not in arg:
            raise ValueError(f"argument {arg!r} is not KEY=value. {USAGE}")
        key, value = arg.split("=", 1)
        out[key.strip().lower()] = value.strip()
    unknown = set(out) - {"run", "episodes", "seed", "step", "render"}
    if unknown:
        raise ValueError(f"unknown key(s) {', '.join(sorted(k.upper() for k in unknown))}. {USAGE}")
    if "run" not in out:
        raise ValueError(f"RUN=<run dir> is required. {USAGE}")
    return out


def main(args: List[str]) -> int:
    from imap_jax.host import ResumeError

    try:
        opts = _parse(args)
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
    message = render_episode(trainer, first_actor, Path(opts.get("render", run_dir / "episode.gif")))
    if message:
        result["render"] = message
    print(json.dumps(result, indent=2))
    return 0
