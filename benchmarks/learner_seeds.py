"""The learner (reward model + advantages + PPO) of one iteration: one seed, SEEDS vmapped, SEEDS in
a `lax.map`, so the cost of batching seeds is a ratio from one run.

    .venv/bin/python benchmarks/learner_seeds.py                       # halfcheetah_2x3, IMAP defaults
    .venv/bin/python benchmarks/learner_seeds.py SEEDS=5 ENV=hopper_3x1
    XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type=dot .venv/bin/python benchmarks/learner_seeds.py
    taskset -c 0 .venv/bin/python benchmarks/bf16_matmul.py           # the matmul peak on one core

Prints seconds per call of the jitted `Trainer.learn` on one collected batch (docs/trainer.md,
"Where the learner's time goes").
"""
from __future__ import annotations

import os
import sys

import jax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from imap_jax import Trainer, parse_overrides  # noqa: E402
from timing import mean_time  # noqa: E402


def main(argv):
    args = [a for a in argv if not a.upper().startswith("SEEDS=")]
    seeds = int(next((a.split("=", 1)[1] for a in argv if a.upper().startswith("SEEDS=")), 5))
    if not any(a.upper().startswith("ENV=") for a in args):
        args = ["ENV=halfcheetah_2x3"] + args
    trainer = Trainer(parse_overrides(args))
    states = jax.jit(jax.vmap(trainer.init))(jax.random.split(jax.random.PRNGKey(0), seeds))
    states, traj, pairs = jax.jit(jax.vmap(trainer.collect))(states)
    p, valid = jax.jit(jax.vmap(trainer.label))(states, pairs)
    batch = (states, traj, pairs, p, valid)
    one = jax.tree_util.tree_map(lambda x: x[0], batch)
    t_one = mean_time(jax.jit(trainer.learn), *one, repeats=4)[0]
    t_vmap = mean_time(jax.jit(jax.vmap(trainer.learn)), *batch, repeats=4)[0]
    t_map = mean_time(jax.jit(lambda *b: jax.lax.map(lambda x: trainer.learn(*x), b)), *batch, repeats=4)[0]
    print(f"{trainer.config.env}, {trainer.config.algo}, jax {jax.__version__}, "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}")
    print(f"learn, 1 seed: {t_one:.3f} s; {seeds} seeds vmapped: {t_vmap:.3f} s ({t_vmap / seeds:.3f} s per seed, "
          f"{t_vmap / seeds / t_one:.2f}x one); {seeds} seeds in lax.map: {t_map:.3f} s ({t_map / seeds / t_one:.2f}x)")


if __name__ == "__main__":
    main(sys.argv[1:])
