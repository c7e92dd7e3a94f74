"""Throughput of the whole training loop vs the env's own rollout, and memory of vmapped seeds.

    make bench-train                               # halfcheetah_2x3, IMAP defaults
    make bench-train ENV=toy_continuous NUM_ENVS=256 ITERS=3
    .venv/bin/python benchmarks/bench_train.py ENV=halfcheetah NUM_ENVS=64 ROLLOUT_LEN=128

Measured in one run, at the same batch (NUM_ENVS x ROLLOUT_LEN):
  env only   lax.scan of the vmapped env.step under random actions (no networks)
  rollout    the trainer's rollout (policy sampling + episode tape writes)
  training   whole iterations: rollout + reward model (rm_steps x Q/V steps) + advantages + PPO
and prints env steps/s of each, the ratio env-only / training (goal: <= 2), and the compiled
memory of `jax.jit(jax.vmap(chunk))` for MEM_SEEDS seeds (default 5): arguments + outputs + XLA
temporaries from `compiled.memory_analysis()`, plus this process's peak RSS.
With BREAKDOWN=1 (default) a SparseMAPPO iteration is timed too, splitting the time into env,
policy rollout, PPO and reward model, and the PPO update's achieved GFLOP/s (its matmul FLOPs,
counted from the networks' kernels) is printed beside a matmul peak measured in this process at
the PPO's own shapes. With COMPARE=fast (default, MaMuJoCo tasks) the same training loop is also
timed with ENV_PHYSICS=fast (MJX), so the default physics' gain is a ratio from one run.
Extra keys (besides Config keys): ITERS (timed iterations, default 2), MEM_SEEDS (default 5),
BREAKDOWN (0 or 1), COMPARE (an ENV_PHYSICS value, or none), TIME_SEEDS (1: also time the
MEM_SEEDS vmapped seeds and project the paper's 10M steps x 5 seeds from that rate),
ACTOR_FROM (a run folder of the same ENV and network sizes: its trained actor, seed 0, is timed
beside the fresh one, rollout and whole iteration, so the cost of a trained policy's gait, e.g.
the physics' contacts, is a ratio from one run; the 10M x 5 projection then uses its rate).
"""
from __future__ import annotations

import os
import platform
import resource
import sys
import time

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from imap_jax import Trainer, load_policy, parse_overrides  # noqa: E402
from timing import mean_time  # noqa: E402

BENCH_KEYS = {"iters": 2, "mem_seeds": 5, "breakdown": 1, "compare": "fast", "time_seeds": 1, "actor_from": ""}
GIB = 2.0 ** 30


def _split_args(argv):
    extra, rest = dict(BENCH_KEYS), []
    for arg in argv:
        key = arg.split("=", 1)[0].lower()
        if key in extra:
            value = arg.split("=", 1)[1]
            extra[key] = value if isinstance(BENCH_KEYS[key], str) else int(value)
        else:
            rest.append(arg)
    return extra, rest


def main(argv):
    extra, args = _split_args(argv)
    if not any(a.lower().startswith("env=") for a in args):
        args = ["ENV=halfcheetah_2x3"] + args
    cfg = parse_overrides(args)
    trainer = Trainer(cfg)
    env, steps = trainer.env, cfg.batch_size
    key = jax.random.PRNGKey(0)
    print(f"machine: {platform.machine()} {os.cpu_count()} CPUs, jax {jax.__version__} on {jax.devices()[0].platform}")
    print(f"task {cfg.env}, algo {cfg.algo}, batch {cfg.num_envs} envs x {cfg.rollout_len} steps = {steps}; "
          f"PPO {cfg.epochs} epochs x {cfg.num_minibatches} minibatches; RM {cfg.rm_steps} steps x {cfg.rm_pairs} pairs "
          f"of {env.episode_length}-step episodes")

    def env_only(env_state, key):
        def step(s, k):
            shape = (cfg.num_envs, env.num_agents) if env.discrete else (cfg.num_envs, env.num_agents, env.action_size)
            if env.discrete:
                logits = jnp.where(s.avail_actions, 0.0, -1e9)
                act = jax.random.categorical(k, logits).astype(jnp.int32)
            else:
                act = jax.random.uniform(k, shape, minval=-1.0, maxval=1.0)
            return jax.vmap(env.step)(s, act), None
        s, _ = jax.lax.scan(step, env_state, jax.random.split(key, cfg.rollout_len))
        return s

    state = jax.jit(trainer.init)(key)
    t_env, _ = mean_time(jax.jit(env_only), state.rollout.env_state, key, repeats=extra["iters"])
    rollout = jax.jit(trainer.rollout)
    t_roll, _ = mean_time(rollout, state.params.actor, state.rollout, key, repeats=extra["iters"])
    t_train, compile_s = _time_iterations(trainer, key, extra["iters"])
    sps = lambda t: steps / t  # noqa: E731
    physics = getattr(env, "physics", None)
    print(f"env only : {sps(t_env):10.0f} env steps/s" + (f" (physics {physics})" if physics else ""))
    print(f"rollout  : {sps(t_roll):10.0f} env steps/s (policy + tape)")
    print(f"training : {sps(t_train):10.0f} env steps/s (rollout + reward model + PPO; first call incl. compile {compile_s:.0f} s)")
    print(f"ratio env-only / training = {t_train / t_env:.2f}x; rollout / env-only = {t_roll / t_env:.2f}x")
    trained = None
    if extra["actor_from"]:
        trained = load_policy(extra["actor_from"], seed=0)
        if trained.env_name != cfg.env:
            raise SystemExit(f"ACTOR_FROM={extra['actor_from']} is a {trained.env_name} run, not {cfg.env}")
        actor = trained.params
        t_roll_trained, _ = mean_time(rollout, actor, state.rollout, key, repeats=extra["iters"])
        t_train_trained, _ = _time_iterations(trainer, key, extra["iters"], actor)
        print(f"trained actor ({extra['actor_from']}, iteration {trained.iteration}): rollout "
              f"{sps(t_roll_trained):10.0f} env steps/s ({t_roll_trained / t_roll:.2f}x the fresh actor's time), "
              f"training {sps(t_train_trained):10.0f} env steps/s ({t_train_trained / t_train:.2f}x)")
        trained = actor
    if physics and extra["compare"] != "none" and extra["compare"] != physics:
        other = Trainer(cfg.replace(env_options=tuple(sorted({**cfg.env_kwargs, "physics": extra["compare"]}.items()))))
        t_other, _ = _time_iterations(other, key, extra["iters"])
        print(f"training with ENV_PHYSICS={extra['compare']}: {sps(t_other):10.0f} env steps/s; "
              f"default physics ({physics}) / {extra['compare']} = {t_other / t_train:.2f}x (goal >= 2x)")
        del other
    if extra["breakdown"]:
        plain = trainer if not trainer.source.uses_preferences else Trainer(cfg.replace(algo="sparse_mappo"))
        t_plain, _ = mean_time(jax.jit(plain.iteration), jax.jit(plain.init)(key), repeats=extra["iters"])
        t_ppo = t_plain - t_roll
        print(f"breakdown per iteration: env {t_env:.2f} s, rollout {t_roll:.2f} s, "
              f"PPO + advantages (sparse_mappo iteration - rollout) {t_ppo:.2f} s, "
              f"reward model + implicit rewards ({cfg.algo} - sparse_mappo) {t_train - t_plain:.2f} s")
        flops = ppo_flops(trainer, state)
        peak = matmul_peak(cfg.minibatch_size, cfg.hidden)
        print(f"PPO update: {flops / 1e9:.1f} GFLOP of matmuls per iteration, {flops / t_ppo / 1e9:.0f} "
              f"GFLOP/s achieved; f32 matmul peak here at [{cfg.minibatch_size}x{cfg.hidden}]x"
              f"[{cfg.hidden}x{cfg.hidden}]: {peak / 1e9:.0f} GFLOP/s ({flops / t_ppo / peak:.2f} of peak)")

    seeds = extra["mem_seeds"]
    keys = jax.random.split(key, seeds)
    states = jax.eval_shape(jax.vmap(trainer.init), keys)
    chunk = jax.jit(jax.vmap(trainer.iteration)).lower(states).compile()
    mem = chunk.memory_analysis()
    if mem is not None:
        total = mem.argument_size_in_bytes + mem.output_size_in_bytes + mem.temp_size_in_bytes
        print(f"memory, {seeds} vmapped seeds, one iteration: arguments {mem.argument_size_in_bytes / GIB:.2f} GiB, "
              f"outputs {mem.output_size_in_bytes / GIB:.2f} GiB, temporaries {mem.temp_size_in_bytes / GIB:.2f} GiB, "
              f"total {total / GIB:.2f} GiB (goal: fits 8 GiB)")
    if extra["time_seeds"]:
        seeded = jax.jit(jax.vmap(trainer.init))(keys)
        if trained is not None:   # every seed starts from the trained actor
            seeded = seeded._replace(params=seeded.params._replace(actor=jax.tree_util.tree_map(
                lambda x: jnp.broadcast_to(x, (seeds,) + x.shape), trained)))
        t_seeds, _ = mean_time(lambda s: chunk(s)[0], seeded, repeats=extra["iters"])
        rate = seeds * steps / t_seeds
        budget = 10e6 * 5 / rate / 3600
        print(f"{seeds} vmapped seeds{' (trained actor)' if trained is not None else ''}: "
              f"{rate:10.0f} env steps/s in all ({t_seeds:.2f} s per iteration); "
              f"the paper's budget (10M steps x 5 seeds) at this rate: {budget:.1f} h (goal <= 2.5 h)")
    print(f"peak RSS of this process: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20:.2f} GiB")


def _time_iterations(trainer, key, iters, actor=None):
    """`-> (seconds per iteration, first call incl. compile)` of `trainer.iteration`, jitted
    (from the actor parameters `actor` when given, else the fresh ones)."""
    iterate = jax.jit(trainer.iteration)
    state = jax.jit(trainer.init)(key)
    if actor is not None:
        state = state._replace(params=state.params._replace(actor=actor))
    t0 = time.perf_counter()
    state, _ = iterate(state)
    jax.block_until_ready(state)
    compile_s = time.perf_counter() - t0
    start = time.perf_counter()
    for _ in range(iters):
        state, _ = iterate(state)
    jax.block_until_ready(state)
    return (time.perf_counter() - start) / iters, compile_s


def _kernel_flops(params, inputs_per_sample):
    """Forward matmul FLOPs per sample: 2 * in * out for every 2-D kernel in `params`."""
    leaves = [x for x in jax.tree_util.tree_leaves(params) if getattr(x, "ndim", 0) == 2]
    return inputs_per_sample * sum(2 * int(k.shape[0]) * int(k.shape[1]) for k in leaves)


def ppo_flops(trainer, state):
    """Matmul FLOPs of one PPO update: epochs x batch x (forward + 2x backward) of the actor on
    every agent and the critic on the global state (bias adds, activations, Adam not counted)."""
    cfg, env = trainer.config, trainer.env
    per_sample = (_kernel_flops(state.params.actor, env.num_agents)
                  + _kernel_flops(state.params.critic, 1))
    return 3 * cfg.epochs * cfg.batch_size * per_sample


def matmul_peak(rows, width, repeats=3):
    """f32 FLOP/s of a dependent chain of [rows x width] @ [width x width] matmuls (jitted)."""
    a = jnp.ones((rows, width), jnp.float32) * 0.01
    w = jnp.eye(width, dtype=jnp.float32)
    chain = 64

    @jax.jit
    def run(a, w):
        return jax.lax.fori_loop(0, chain, lambda i, x: x @ w, a)

    best, _ = min((mean_time(run, a, w) for _ in range(repeats)), key=lambda r: r[0])
    return chain * 2 * rows * width * width / best


if __name__ == "__main__":
    main(sys.argv[1:])
