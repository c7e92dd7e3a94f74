"""Outcomes of the combat grid's built-in AI playing both sides (AI vs AI).

    python benchmarks/combat_outcomes.py [ENVS=1024] [STEPS=200] [P_REFLECT=1.0] [SEED=0]
        [SCENARIOS=protoss_5_vs_5,terran_5_vs_5,zerg_5_vs_5]

Method: ENVS envs under `vmap`, the allies played by `env.heuristic_actions` and the enemies
by the same AI, STEPS steps in one `lax.scan`; the first episode of each env is scored: won
(every enemy fighter dead, an ally fighter alive), lost (the reverse), double wipe (both sides'
fighters die in the same step; SMACv2 scores it a draw for protoss/zerg, a loss for terran) or
time-out; read from the terminal features. P_REFLECT=1.0 gives mirrored starts, where the
two sides are equal in law, so won and lost should come out even.
"""
from __future__ import annotations

import os
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import envs  # noqa: E402
from envs.combat import features as F  # noqa: E402

DEFAULTS = {"ENVS": "1024", "STEPS": "200", "P_REFLECT": "1.0", "SEED": "0",
            "SCENARIOS": "protoss_5_vs_5,terran_5_vs_5,zerg_5_vs_5"}


def first_outcomes(env, num_envs: int, steps: int, key: jax.Array) -> dict:
    """Fractions of first episodes won / lost / double wipe / time-out (and unfinished)."""

    def rollout(key):
        state = jax.vmap(env.reset)(jax.random.split(key, num_envs))

        def body(state, _):
            nxt = jax.vmap(env.step)(state, jax.vmap(env.heuristic_actions)(state))
            return nxt, (nxt.done, nxt.terminated, nxt.metrics["won"], nxt.features,
                         nxt.metrics["episode_length"])

        return jax.lax.scan(body, state, None, length=steps)[1]

    done, term, won, feats, length = map(np.asarray, jax.jit(rollout)(key))
    finished = done.any(axis=0)
    first = np.argmax(done, axis=0)
    cols = np.arange(num_envs)
    won, term = won[first, cols] > 0, term[first, cols]
    # Fighters (non-Medivacs) left on each side at the end, from the terminal features.
    f = F.unpack(feats[first, cols], env.num_allies, env.num_enemies)
    healer = env.table.is_healer
    ally_left = ((f["ally_health"] > 0) & ~healer[f["ally_type"].astype(int)]).any(-1)
    enemy_left = ((f["enemy_health"] > 0) & ~healer[f["enemy_type"].astype(int)]).any(-1)
    wipe = term & ~ally_left & ~enemy_left
    lost = term & ~ally_left & enemy_left
    timeout = ~term
    f = lambda x: float(np.mean(x & finished))  # noqa: E731
    return {"won": f(won), "lost": f(lost), "double_wipe": f(wipe), "timeout": f(timeout),
            "unfinished": float(np.mean(~finished)),
            "mean_length": float(np.mean(length[first, cols][finished]))}


def main(argv) -> None:
    opts = dict(DEFAULTS)
    for arg in argv:
        key, value = arg.split("=", 1)
        if key not in DEFAULTS:
            raise SystemExit(f"unknown option {key}; options: {', '.join(DEFAULTS)}")
        opts[key] = value
    num_envs, steps = int(opts["ENVS"]), int(opts["STEPS"])
    print(f"AI vs AI, {num_envs} envs, first episode each, p_reflect={opts['P_REFLECT']}, "
          f"jax {jax.__version__}")
    for name in opts["SCENARIOS"].split(","):
        env = envs.make(name, p_reflect=float(opts["P_REFLECT"]))
        start = time.monotonic()
        out = first_outcomes(env, num_envs, steps, jax.random.PRNGKey(int(opts["SEED"])))
        print(f"{name}: won {out['won']:.1%}  lost {out['lost']:.1%}  "
              f"double wipe {out['double_wipe']:.1%}  time-out {out['timeout']:.1%}  "
              f"unfinished {out['unfinished']:.1%}  mean length {out['mean_length']:.1f}  "
              f"({time.monotonic() - start:.0f} s)", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
