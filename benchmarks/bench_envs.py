"""Env throughput and physics-preset drift of the MaMuJoCo envs, against peers in one run.

    make bench-envs                                   # speed table, every task
    make bench-envs TASKS=halfcheetah_2x3 BATCH=256,2048 STEPS=20
    make bench-envs MODE=drift                        # presets' deviation from faithful / native
    make bench-envs QUICK=1                           # one small batch, fewer repeats
    make bench-envs TASKS=ant_2x4 BATCH=2048 COLUMNS=rollout,native   # the CPU columns only
    make bench-envs MODE=options TASKS=halfcheetah_2x3 BATCH=1024   # solver / model options

MODE=speed prints env steps/s (one env step = frame_skip physics steps) for
  rollout  plain MuJoCo C `mujoco.rollout` on THREADS threads (default: every core), the XML's
           solver, open-loop random controls: the CPU's limit, the peer
  native   the project's env with physics='native' (the default on CPU): the same engine called
           from inside `jit(scan(vmap(env.step)))`, with obs, rewards, auto-reset, bookkeeping
  mjx      the project's env with physics='fast' (MJX, the default on GPU/TPU)
  raw mjx  `jit(scan(vmap(frame_skip x mjx.step)))` at the 'fast' preset, random controls
and the ratios native/rollout (goal >= 0.8 at 2048 envs) and native/mjx. Best of REPEATS timed
calls after a compile call.

MODE=drift compares each physics preset with native MuJoCo (float64, the XML's solver) and with
the faithful preset: one-step reward error from the states of a native random trajectory, and
the episode return of free-running episodes under the same actions from the same start.

MODE=options times raw MJX (as `raw` above) under solver and model options that might buy speed
(Jacobian layout, CG solver, 1-2 iterations, no implicit damping, an unrolled frame-skip loop)
beside native MuJoCo at the default preset in the same run, with each option's one-step reward
error against the default preset's from the same random states: which levers exist on this
machine, and what each costs in fidelity.
"""
from __future__ import annotations

import functools
import os
import platform
import sys
import time
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx, rollout

from envs import mamujoco
from envs.core import batch_rollout, uniform_actions
from envs.mamujoco.env import ACCELERATOR_PHYSICS, PHYSICS_PRESETS, load_model
from envs.mamujoco.native import available_threads
from envs.mamujoco.tasks import hopper_healthy
from timing import best_time

DEFAULTS = {
    "MODE": "speed",
    "TASKS": ",".join(mamujoco.NAMES),
    "BATCH": "256,2048",
    "STEPS": "10",
    "REPEATS": "2",
    "THREADS": str(available_threads()),
    "QUICK": "0",
    "COLUMNS": "rollout,native,mjx,raw",   # MODE=speed: which columns to time (the others print -)
    "DRIFT_TASKS": "halfcheetah_2x3,hopper_3x1,swimmer_2x1,reacher_2x1",
    "DRIFT_STATES": "200",
    "DRIFT_EPISODES": "4",
    "OPTION_STATES": "64",
}


def parse_args(argv):
    """KEY=value arguments (as `make bench-envs KEY=value` passes them) over DEFAULTS."""
    args = dict(DEFAULTS)
    for item in argv:
        key, sep, value = item.partition("=")
        key = key.lstrip("-").upper()
        if not sep or key not in DEFAULTS:
            raise SystemExit(f"unknown argument {item!r}; valid keys: {', '.join(DEFAULTS)}")
        args[key] = value
    if args["QUICK"] == "1":
        args.update(BATCH="128", STEPS="5", REPEATS="1", DRIFT_STATES="60", DRIFT_EPISODES="2")
    return args


def machine() -> str:
    return (f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
            f"jax {jax.__version__} on {jax.default_backend()}, mujoco {mujoco.__version__}")


# ------------------------------------------------------------------ speed
def native_steps_per_s(model, frame_skip, batch, steps, threads, repeats):
    data = mujoco.MjData(model)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.zeros((batch, mujoco.mj_stateSize(model, spec)))
    mujoco.mj_getState(model, data, state0[0], spec)
    state0[:] = state0[0]
    ctrl = np.random.default_rng(0).uniform(-1, 1, (batch, steps, model.nu))
    ctrl = np.repeat(ctrl, frame_skip, axis=1)  # hold each action for frame_skip physics steps
    datas = [mujoco.MjData(model) for _ in range(threads)]
    with rollout.Rollout(nthread=threads) as r:
        _, sec = best_time(lambda: r.rollout([model] * batch, datas, state0, ctrl), repeats)
    return batch * steps / sec


def raw_mjx_fn(model, frame_skip, batch, steps, unroll=False):
    mx = mjx.put_model(model)
    d0 = mjx.make_data(mx).replace(time=jnp.zeros((), jnp.float32))

    def env_step(d, u):
        d = d.replace(ctrl=u)

        def sub(d, _):
            d = mjx.step(mx, d)
            return d.replace(time=d.time.astype(jnp.float32)), None

        return jax.lax.scan(sub, d, None, length=frame_skip, unroll=frame_skip if unroll else 1)[0]

    def run(key):
        ds = jax.vmap(lambda _: d0)(jnp.arange(batch))

        def body(ds, k):
            u = jax.random.uniform(k, (batch, model.nu), jnp.float32, -1, 1)
            return jax.vmap(env_step)(ds, u), None

        ds, _ = jax.lax.scan(body, ds, jax.random.split(key, steps))
        return ds.qpos

    return jax.jit(run)


def env_fn(env, batch, steps):
    run = batch_rollout(env, batch, steps, act=functools.partial(uniform_actions, env))
    return jax.jit(lambda key: run(key)[0].obs)


def speed(args):
    batches = [int(b) for b in args["BATCH"].split(",")]
    steps, repeats, threads = int(args["STEPS"]), int(args["REPEATS"]), int(args["THREADS"])
    print(f"rollout and native on {threads} threads; mjx = preset {ACCELERATOR_PHYSICS} "
          f"{PHYSICS_PRESETS[ACCELERATOR_PHYSICS]}; {steps} env steps per timed call, best of "
          f"{repeats}; env steps/s")
    head = (f"{'task':16} {'batch':>6} {'rollout':>9} {'native':>9} {'mjx':>9} {'raw mjx':>9}"
            f" {'native/rollout':>14} {'native/mjx':>10}")
    print(head)
    print("-" * len(head))
    columns = set(args["COLUMNS"].split(","))
    unknown = columns - {"rollout", "native", "mjx", "raw"}
    if unknown:
        raise SystemExit(f"COLUMNS: unknown {', '.join(sorted(unknown))}; choose from rollout, native, mjx, raw")
    nan = float("nan")
    for name in args["TASKS"].split(","):
        native = mamujoco.make(name, physics="native")
        mjx_env = mamujoco.make(name, physics=ACCELERATOR_PHYSICS)
        fs = native.task.frame_skip
        for batch in batches:
            key = jax.random.PRNGKey(0)
            rate = lambda t: batch * steps / t  # noqa: E731

            def timed(column, make_fn):   # env steps/s of a column, NaN when it is not asked for
                return rate(best_time(lambda f=make_fn(): f(key), repeats)[1]) if column in columns else nan
            peer = (native_steps_per_s(native.model, fs, batch, steps, threads, repeats)
                    if "rollout" in columns else nan)
            ours = timed("native", lambda: env_fn(native, batch, steps))
            mjx_rate = timed("mjx", lambda: env_fn(mjx_env, batch, steps))
            raw = timed("raw", lambda: raw_mjx_fn(mjx_env.model, fs, batch, steps))
            print(f"{name:16} {batch:>6} {peer:>9.0f} {ours:>9.0f} {mjx_rate:>9.0f} {raw:>9.0f}"
                  f" {ours / peer:>14.3f} {ours / mjx_rate:>10.2f}", flush=True)


# ------------------------------------------------------------------ drift
def native_trajectory(model, task, n, seed):
    """States (qpos, qvel, warm start) and actions along a native random trajectory."""
    rng = np.random.default_rng(seed)
    d = mujoco.MjData(model)
    env = SimpleNamespace(qpos0=model.qpos0.astype(np.float32), qvel0=np.zeros(model.nv, np.float32))
    states, acts = [], []
    key = jax.random.PRNGKey(seed)
    q, v = task.sample_reset(key, env.qpos0, env.qvel0)
    d.qpos[:], d.qvel[:] = np.asarray(q), np.asarray(v)
    mujoco.mj_forward(model, d)
    for t in range(n):
        a = rng.uniform(-1, 1, model.nu)
        states.append((d.qpos.copy(), d.qvel.copy(), d.qacc_warmstart.copy()))
        acts.append(a)
        d.ctrl[:] = a
        mujoco.mj_step(model, d, nstep=task.frame_skip)
        if task.scenario == "Hopper" and not bool(_healthy_np(d)):
            key, sub = jax.random.split(key)
            q, v = task.sample_reset(sub, env.qpos0, env.qvel0)
            mujoco.mj_resetData(model, d)
            d.qpos[:], d.qvel[:] = np.asarray(q), np.asarray(v)
            mujoco.mj_forward(model, d)
    return states, np.array(acts)


def _healthy_np(d):
    return hopper_healthy(jnp.asarray(d.qpos), jnp.asarray(d.qvel))


def native_reward(model, task, qpos, qvel, warm, ctrl):
    d = mujoco.MjData(model)
    d.qpos[:], d.qvel[:], d.qacc_warmstart[:] = qpos, qvel, warm
    mujoco.mj_forward(model, d)
    before = d.qpos.copy()
    d.ctrl[:] = ctrl
    mujoco.mj_step(model, d, nstep=task.frame_skip)
    view = SimpleNamespace(qpos=jnp.asarray(d.qpos), qvel=jnp.asarray(d.qvel),
                           xpos=jnp.asarray(d.xpos))
    reward, unhealthy = task.reward(jnp.asarray(before), view, jnp.asarray(ctrl),
                                    model.opt.timestep * task.frame_skip)
    return float(reward), d


def to_agent_actions(env, ctrl):
    """`[..., nu]` single-agent controls -> `[..., N, action_size]` agent actions."""
    out = np.zeros(ctrl.shape[:-1] + (env.num_agents * env.action_size,), np.float32)
    out[..., env._act_index] = ctrl
    return out.reshape(ctrl.shape[:-1] + (env.num_agents, env.action_size))


def native_episode_return(model, task, qpos, qvel, ctrls, length):
    d = mujoco.MjData(model)
    d.qpos[:], d.qvel[:] = qpos, qvel
    mujoco.mj_forward(model, d)
    total = 0.0
    for t in range(length):
        before = d.qpos.copy()
        d.ctrl[:] = ctrls[t]
        mujoco.mj_step(model, d, nstep=task.frame_skip)
        view = SimpleNamespace(qpos=jnp.asarray(d.qpos), qvel=jnp.asarray(d.qvel),
                               xpos=jnp.asarray(d.xpos))
        r, unhealthy = task.reward(jnp.asarray(before), view, jnp.asarray(ctrls[t]),
                                   model.opt.timestep * task.frame_skip)
        total += float(r)
        if bool(unhealthy):
            break
    return total


def drift(args):
    n_states, n_eps = int(args["DRIFT_STATES"]), int(args["DRIFT_EPISODES"])
    print(f"one-step |reward error| over {n_states} states of a native random trajectory; "
          f"free-running episode returns over {n_eps} episodes (same start, same actions)")
    head = (f"{'task':16} {'preset':9} {'median':>9} {'p99':>9} {'max':>9} "
            f"{'|R-R_nat|':>10} {'|R-R_fai|':>10} {'R_native':>10}")
    print(head)
    print("-" * len(head))
    for name in args["DRIFT_TASKS"].split(","):
        base = mamujoco.make(name, physics="faithful")
        task, native_model = base.task, base.model
        states, acts = native_trajectory(native_model, task, n_states, seed=0)
        ref = np.array([native_reward(native_model, task, q, v, w, a)[0]
                        for (q, v, w), a in zip(states, acts)])
        rng = np.random.default_rng(1)
        length = base.episode_length
        ep_ctrl = rng.uniform(-1, 1, (n_eps, length, native_model.nu))
        starts = [task.sample_reset(k, base.qpos0, base.qvel0)
                  for k in jax.random.split(jax.random.PRNGKey(2), n_eps)]
        ep_native = np.array([native_episode_return(native_model, task, np.asarray(q),
                                                    np.asarray(v), ep_ctrl[i], length)
                              for i, (q, v) in enumerate(starts)])
        returns = {}
        for preset in PHYSICS_PRESETS:
            env = mamujoco.make(name, physics=preset)

            def one(q, v, w, a, env=env):
                s = env.reset_to(jax.random.PRNGKey(0), q, v)
                s = s.replace(internal=s.internal.replace(warmstart=w))
                return env.step(s, a).metrics["episode_return"]

            Q, V, W = (jnp.asarray(np.array([s[i] for s in states]), jnp.float32)
                       for i in range(3))
            ours = np.asarray(jax.jit(jax.vmap(one))(Q, V, W, jnp.asarray(
                to_agent_actions(env, acts))))
            err = np.abs(ours - ref)

            def episode(q, v, actions, env=env):
                s = env.reset_to(jax.random.PRNGKey(0), q, v)

                def body(carry, a):
                    s, ret, alive = carry
                    s = env.step(s, a)
                    ret = jnp.where(alive, s.metrics["episode_return"], ret)
                    return (s, ret, alive & ~s.done), None

                init = (s, jnp.zeros(()), jnp.ones((), bool))
                return jax.lax.scan(body, init, actions)[0][1]

            q0 = jnp.stack([s[0] for s in starts])
            v0 = jnp.stack([s[1] for s in starts])
            ep_actions = jnp.asarray(to_agent_actions(env, ep_ctrl)).swapaxes(0, 1)
            rets = np.asarray(jax.jit(jax.vmap(episode, (0, 0, 1)))(q0, v0, ep_actions))
            returns[preset] = rets
            vs_fai = np.abs(rets - returns["faithful"]).mean()
            print(f"{name:16} {preset:9} {np.median(err):>9.1e} {np.quantile(err, .99):>9.1e}"
                  f" {err.max():>9.1e} {np.abs(rets - ep_native).mean():>10.3f}"
                  f" {vs_fai:>10.3f} {ep_native.mean():>10.2f}", flush=True)


# ------------------------------------------------------------------ options
def _options():
    """name -> (edit of an MjModel at the default preset, frame-skip unroll)."""
    jac, dsbl = mujoco.mjtJacobian, mujoco.mjtDisableBit

    def setter(**kw):
        def edit(m):
            for key, value in kw.items():
                setattr(m.opt, key, value)
        return edit

    def no_eulerdamp(m):
        m.opt.disableflags |= dsbl.mjDSBL_EULERDAMP

    keep = setter()
    return {
        "default preset": (keep, 1),
        "dense jacobian": (setter(jacobian=jac.mjJAC_DENSE), 1),
        "sparse jacobian": (setter(jacobian=jac.mjJAC_SPARSE), 1),
        "frame-skip unrolled": (keep, 0),
        "CG solver": (setter(solver=mujoco.mjtSolver.mjSOL_CG), 1),
        "2 iterations": (setter(iterations=2, ls_iterations=4), 1),
        "1 iteration": (setter(iterations=1, ls_iterations=4), 1),
        "no implicit damping": (no_eulerdamp, 1),
    }


def _one_step_velocity(model, frame_skip, qpos, qvel, ctrl):
    """Forward velocity (the reward's main term) after one env step from each state, MJX."""
    mx = mjx.put_model(model)
    d0 = mjx.make_data(mx)

    def one(q, v, u):
        d = d0.replace(qpos=q, qvel=v, ctrl=u)
        x0 = d.qpos[0]
        d = jax.lax.fori_loop(0, frame_skip, lambda i, x: mjx.step(mx, x), d)
        return (d.qpos[0] - x0) / (model.opt.timestep * frame_skip)

    return np.asarray(jax.jit(jax.vmap(one))(qpos, qvel, ctrl))


def options(args):
    batch = int(args["BATCH"].split(",")[-1])
    steps, repeats, threads = int(args["STEPS"]), int(args["REPEATS"]), int(args["THREADS"])
    n_states = int(args["OPTION_STATES"])
    print(f"raw MJX at {batch} envs under each option vs native MuJoCo at the default preset "
          f"({ACCELERATOR_PHYSICS} {PHYSICS_PRESETS[ACCELERATOR_PHYSICS]}); error: one-step forward velocity "
          f"vs the default preset from {n_states} random states")
    head = f"{'task':16} {'option':22} {'env steps/s':>11} {'/native':>8} {'/default':>9} {'max err':>9}"
    print(head)
    print("-" * len(head))
    for name in args["TASKS"].split(","):
        env = mamujoco.make(name)
        fs = env.task.frame_skip
        native = native_steps_per_s(env.model, fs, batch, steps, threads, repeats)
        rng = np.random.default_rng(0)
        qpos = env.model.qpos0 + 0.1 * rng.standard_normal((n_states, env.model.nq))
        qvel = 0.5 * rng.standard_normal((n_states, env.model.nv))
        ctrl = rng.uniform(-1, 1, (n_states, env.model.nu))
        reference, base = None, None
        for label, (edit, unroll) in _options().items():
            model = load_model(env.task, ACCELERATOR_PHYSICS)
            edit(model)
            fn = raw_mjx_fn(model, fs, batch, steps, unroll=bool(unroll == 0))
            _, sec = best_time(lambda f=fn: f(jax.random.PRNGKey(0)), repeats)
            rate = batch * steps / sec
            vel = _one_step_velocity(model, fs, qpos, qvel, ctrl)
            reference = vel if reference is None else reference
            base = rate if base is None else base
            print(f"{name:16} {label:22} {rate:>11.0f} {rate / native:>8.3f} {rate / base:>9.2f}"
                  f" {np.max(np.abs(vel - reference)):>9.1e}", flush=True)
        print(f"{name:16} {'native MuJoCo':22} {native:>11.0f} {1.0:>8.3f}")


def main(argv):
    args = parse_args(argv)
    print(f"bench_envs MODE={args['MODE']} on {machine()}, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")
    if args["MODE"] == "speed":
        speed(args)
    elif args["MODE"] == "drift":
        drift(args)
    elif args["MODE"] == "options":
        options(args)
    else:
        raise SystemExit(f"unknown MODE {args['MODE']!r}; valid: speed, drift, options")


if __name__ == "__main__":
    main(sys.argv[1:])
