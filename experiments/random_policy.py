"""What a policy that learned nothing scores: the dense episode return of the uniform random
policy (each agent's actions uniform in its action range, `envs.core.uniform_actions`) and of the
zero action (what a fresh Gaussian actor's deterministic evaluation plays, its mean being ~0), per
task. The floor a learnability check must clear.

    python -m experiments.random_policy TASKS=walker2d_2x3,ant_4x2,humanoid_9_8 [ENVS=16] [SEED=0]

Runs `ENVS` envs for one episode length (`env.episode_length` steps; episodes that end early
restart, and every episode that ends within the window counts); prints one markdown row per task:
episodes, mean +- std of their dense return, for both policies.
"""
from __future__ import annotations

import sys
from typing import Dict

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs.core import batch_rollout, uniform_actions

OPTIONS = {"TASKS": "walker2d_2x3,ant_4x2,humanoid_9_8,humanoidstandup_9_8", "ENVS": "16",
           "SEED": "0"}


def episode_returns(env, act, num_envs: int, seed: int) -> np.ndarray:
    """Dense returns `[K]` of the episodes that end within `env.episode_length` steps of
    `num_envs` envs under `act(states, key) -> actions`."""
    record = lambda s: (s.terminated | s.truncated, s.metrics["episode_return"])  # noqa: E731
    run = jax.jit(batch_rollout(env, num_envs, env.episode_length, act, record))
    _, (done, ret) = jax.device_get(run(jax.random.PRNGKey(seed)))
    return np.asarray(ret)[np.asarray(done)]


def zero_actions(env, states, key):
    batch = states.obs.shape[0]
    return jnp.zeros((batch, env.num_agents, env.action_size), jnp.float32)


def measure(name: str, num_envs: int, seed: int) -> Dict[str, np.ndarray]:
    env = envs.make(name)
    return {"uniform": episode_returns(env, lambda s, k: uniform_actions(env, s, k), num_envs, seed),
            "zero": episode_returns(env, lambda s, k: zero_actions(env, s, k), num_envs, seed)}


def main(argv) -> None:
    opts = dict(OPTIONS)
    for arg in argv:
        key, sep, value = arg.partition("=")
        if not sep or key not in opts:
            raise SystemExit(f"unknown argument {arg!r}; valid keys: {', '.join(opts)}")
        opts[key] = value
    print(f"jax {jax.__version__} on {jax.default_backend()}; {opts['ENVS']} envs x one episode "
          f"length, seed {opts['SEED']}; dense episode return")
    print("| task | uniform random: episodes | mean +- std | zero action: episodes | mean +- std |")
    print("|---|---|---|---|---|")
    for name in opts["TASKS"].split(","):
        r = measure(name, int(opts["ENVS"]), int(opts["SEED"]))
        cells = [f"{len(v)} | {v.mean():.1f} +- {v.std():.1f}" if len(v) else "0 | -"
                 for v in (r["uniform"], r["zero"])]
        print(f"| {name} | {cells[0]} | {cells[1]} |", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
