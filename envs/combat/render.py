"""Render one combat episode to an animated GIF or a PNG strip of frames.

    python -m envs.combat.render SCENARIO OUT.gif [--policy heuristic|random] [--seed 0]
                                 [--p-reflect 0.5] [--every 1]
    python -m envs.combat.render protoss_5_vs_5 episode.png --every 8   # a strip of frames

Allies are blue, enemies red; the marker tells the type (legend), the bar above a unit its
health (green) and shield (cyan); a line from a unit to its target marks an attack (orange) or a
heal (green) in that step; dead units are grey crosses.
"""
from __future__ import annotations

import argparse
import io
from typing import Dict, List

import jax
import jax.numpy as jnp
import numpy as np

from envs.combat import env as combat_env
from envs.combat import units as U

MARKERS = ("o", "s", "^")
ALLY_COLOUR, ENEMY_COLOUR = "#1f5fbf", "#c0392b"
BAR_WIDTH, BAR_HEIGHT = 1.4, 0.25


def rollout(env: combat_env.CombatEnv, key: jax.Array, policy: str) -> List[Dict[str, np.ndarray]]:
    """Frames of one episode, from the reset to the step that ends it (no auto-reset)."""
    key_reset, key_policy = jax.random.split(key)
    state = env.reset(key_reset)

    @jax.jit
    def step(state, key):
        if policy == "heuristic":
            actions = env.heuristic_actions(state)
        else:
            actions = jax.random.categorical(key, jnp.where(state.avail_actions, 0.0, -jnp.inf))
        internal, won, terminated = env.advance(state.internal, actions)
        avail = env.avail_actions(internal.units)
        return state.replace(internal=internal, avail_actions=avail), won, terminated

    def frame(internal, won):
        u = internal.units
        return {"pos": np.asarray(u.pos), "health": np.asarray(u.health),
                "shield": np.asarray(u.shield), "utype": np.asarray(u.utype),
                "fired": np.asarray(internal.fired), "target": np.asarray(internal.target),
                "steps": int(internal.steps), "won": bool(won)}

    frames = [frame(state.internal, False)]
    for key_step in jax.random.split(key_policy, env.episode_length):
        state, won, terminated = step(state, key_step)
        frames.append(frame(state.internal, won))
        if bool(terminated):
            break
    return frames


def draw(ax, env: combat_env.CombatEnv, f: Dict[str, np.ndarray]) -> None:
    """Draw one frame on a matplotlib axis."""
    from matplotlib.patches import Circle

    n = env.num_allies
    table = env.table
    ax.set_xlim(0, U.MAP_SIZE)
    ax.set_ylim(0, U.MAP_SIZE)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    alive = f["health"] > 0
    for a in np.nonzero(f["fired"])[0]:
        t = f["target"][a]
        if t < 0:
            continue
        colour = "#27ae60" if table.is_healer[f["utype"][a]] else "#e67e22"
        ax.plot(*zip(f["pos"][a], f["pos"][t]), color=colour, lw=1.2, alpha=0.9, zorder=1)
    for i, (x, y) in enumerate(f["pos"]):
        ut = f["utype"][i]
        colour = ALLY_COLOUR if i < n else ENEMY_COLOUR
        if table.splash_on_self[ut] and f["fired"][i]:
            ax.add_patch(Circle((x, y), table.splash_radius[ut], color="#e67e22", alpha=0.3))
        if not alive[i]:
            ax.plot(x, y, "x", color="#999999", ms=5, zorder=2)
            continue
        size = 6 + 6 * table.radius[ut]
        ax.plot(x, y, MARKERS[ut], color=colour, ms=size, mec="black", mew=0.5, zorder=3)
        left, top = x - BAR_WIDTH / 2, y + 0.6 + table.radius[ut]
        ax.add_patch(_rect(left, top, BAR_WIDTH, "#dddddd"))
        ax.add_patch(_rect(left, top, BAR_WIDTH * f["health"][i] / table.max_health[ut],
                           "#2ecc71"))
        if table.max_shield[ut] > 0:
            ax.add_patch(_rect(left, top + BAR_HEIGHT, BAR_WIDTH * f["shield"][i]
                               / table.max_shield[ut], "#3fc1e0"))
    status = ("  WON" if f["won"] else "")
    ax.set_title(f"{env.name}  step {f['steps']}{status}", fontsize=9)


def _rect(x, y, width, colour):
    from matplotlib.patches import Rectangle

    return Rectangle((x, y), max(width, 0.0), BAR_HEIGHT, color=colour, lw=0, zorder=4)


def legend(ax, env: combat_env.CombatEnv) -> None:
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], marker=MARKERS[i], ls="", color="grey", mec="black", label=name)
               for i, name in enumerate(env.unit_type_names)]
    handles += [Line2D([], [], marker="o", ls="", color=ALLY_COLOUR, label="ally"),
                Line2D([], [], marker="o", ls="", color=ENEMY_COLOUR, label="enemy")]
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.01), fontsize=6,
              ncol=5, frameon=False, handletextpad=0.1, columnspacing=0.6)


def to_image(fig) -> np.ndarray:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=fig.dpi)
    buf.seek(0)
    from PIL import Image

    return np.asarray(Image.open(buf).convert("RGB"))


def render(scenario: str, out: str, policy: str = "heuristic", seed: int = 0,
           p_reflect: float = 0.5, every: int = 1) -> int:
    """Write the episode to `out` (.gif: animation; .png: a strip of every `every`-th frame).

    Returns the number of frames drawn.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    from envs.combat import make

    env = make(scenario, p_reflect=p_reflect)
    frames = rollout(env, jax.random.PRNGKey(seed), policy)
    chosen = frames[::every] + ([frames[-1]] if (len(frames) - 1) % every else [])
    images = []
    for f in chosen:
        fig, ax = plt.subplots(figsize=(3.6, 3.9), dpi=90)
        draw(ax, env, f)
        legend(ax, env)
        fig.tight_layout()
        images.append(to_image(fig))
        plt.close(fig)
    if out.endswith(".gif"):
        pil = [Image.fromarray(im) for im in images]
        pil[0].save(out, save_all=True, append_images=pil[1:], duration=120, loop=0)
    else:
        per_row = 6
        rows = [np.concatenate(images[i:i + per_row] + [np.full_like(images[0], 255)]
                               * (per_row - len(images[i:i + per_row])), axis=1)
                for i in range(0, len(images), per_row)]
        Image.fromarray(np.concatenate(rows, axis=0)).save(out, optimize=True)
    return len(chosen)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario")
    parser.add_argument("out", help="OUT.gif (animation) or OUT.png (strip of frames)")
    parser.add_argument("--policy", choices=("heuristic", "random"), default="heuristic",
                        help="allies' policy: the built-in AI (default) or random valid actions")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--p-reflect", type=float, default=0.5)
    parser.add_argument("--every", type=int, default=1, help="draw every k-th step")
    args = parser.parse_args(argv)
    count = render(args.scenario, args.out, args.policy, args.seed, args.p_reflect, args.every)
    print(f"wrote {args.out}: {count} frames of {args.scenario} ({args.policy} allies)")


if __name__ == "__main__":
    main()
