"""Where Ant's MJX one step departs from MuJoCo C: one env step from the states of a native random
trajectory, on the native backend (bit for bit with mamujoco_v1) and on the MJX `faithful`
preset, compared block by block (qpos, qvel, cfrc_ext per body) and before/after the contact
forces' clip (Ant's observation clips cfrc_ext to [-1, 1]).

    python benchmarks/ant_mjx_diagnosis.py [STATES=64] [SEED=0]
    python benchmarks/ant_mjx_diagnosis.py MODE=raw [X64=1]   # MJX itself against mj_step
    python benchmarks/ant_mjx_diagnosis.py MODE=variants      # which part of the model it is

`MODE=raw` leaves the env out: the same states stepped `frame_skip` times by MuJoCo C (`mj_step`,
float64) and by `mjx.step` on `mjx.put_model` of the same model, in float32 or, with `X64=1`,
float64 (jax_enable_x64), so that MJX's own departure and its float precision's share show.
`MODE=variants` steps both engines (MJX float32) on copies of the model with one thing changed
each (the integrator, joint limits, contacts, friction, margins, the friction cone) and prints
the qvel error of each, and how many of the states miss by more than 1e-3.
"""
from __future__ import annotations

import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from envs import mamujoco  # noqa: E402
from envs.mamujoco.tasks import cfrc_ext  # noqa: E402


def trajectory(env, n: int, seed: int):
    """`(qpos [n, nq], qvel [n, nv], actions [n, N, A])` along a native random trajectory."""
    rng = np.random.default_rng(seed)
    step = jax.jit(env.step)
    state = env.reset(jax.random.PRNGKey(seed))
    rows = []
    for _ in range(n):
        act = rng.uniform(-1, 1, (env.num_agents, env.action_size)).astype(np.float32)
        rows.append((np.asarray(state.internal.qpos), np.asarray(state.internal.qvel), act))
        state = step(state, act)
    return [np.stack(x) for x in zip(*rows)]


def one_step(env, qpos, qvel, act):
    """`(qpos, qvel, cfrc_ext [nbody, 6], obs, reward)` after one env step from each state."""
    def go(q, v, a):
        s = env.reset_to(jax.random.PRNGKey(0), q, v)
        phys, d = env.advance(s.internal, env.actions_to_ctrl(a))
        out = env.step(s, a)
        return d.qpos, d.qvel, cfrc_ext(d), out.final_obs, out.reward
    return jax.device_get(jax.jit(jax.vmap(go))(qpos, qvel, act))


def row(name, a, b):
    err = np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))
    scale = np.abs(np.asarray(b, np.float64))
    print(f"{name:34} median {np.median(err):9.2e}  p99 {np.quantile(err, 0.99):9.2e}  max {err.max():9.2e}"
          f"  (|ref| median {np.median(scale):8.2e})")


def raw(native, qpos, qvel, act, x64: bool):
    """`(C qvel, MJX qvel, C cfrc_ext, MJX cfrc_ext, contacts per state)` after frame_skip steps."""
    import mujoco
    from mujoco import mjx

    m = native.model
    skip = native.task.frame_skip
    ctrls = np.stack([np.asarray(native.actions_to_ctrl(a)) for a in act]).astype(np.float64)
    c_qvel, c_cfrc, ncon = [], [], []
    d = mujoco.MjData(m)
    for q, v, u in zip(qpos, qvel, ctrls):
        mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:], d.ctrl[:] = q, v, u
        for _ in range(skip):
            mujoco.mj_step(m, d)
        mujoco.mj_rnePostConstraint(m, d)
        c_qvel.append(d.qvel.copy())
        c_cfrc.append(d.cfrc_ext.copy())
        ncon.append(d.ncon)
    dtype = np.float64 if x64 else np.float32
    mx = mjx.put_model(m)
    d0 = mjx.make_data(mx)

    def go(q, v, u):
        dd = d0.replace(qpos=q, qvel=v, ctrl=u)
        dd = jax.lax.fori_loop(0, skip, lambda _, x: mjx.step(mx, x), dd)
        dd = mjx.rne_postconstraint(mx, dd)
        return dd.qvel, dd._impl.cfrc_ext

    j_qvel, j_cfrc = jax.device_get(jax.jit(jax.vmap(go))(
        *(jnp.asarray(x.astype(dtype)) for x in (qpos, qvel, ctrls))))
    return np.array(c_qvel), j_qvel, np.array(c_cfrc), j_cfrc, np.array(ncon)


def c_and_mjx_qvel(m, qpos, qvel, ctrls, skip: int):
    """`(C qvel, MJX float32 qvel)` `[n, nv]` after `skip` steps of model `m` from each state."""
    import mujoco
    from mujoco import mjx

    d, ref = mujoco.MjData(m), []
    for q, v, u in zip(qpos, qvel, ctrls):
        mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:], d.ctrl[:] = q, v, u
        for _ in range(skip):
            mujoco.mj_step(m, d)
        ref.append(d.qvel.copy())
    mx = mjx.put_model(m)
    d0 = mjx.make_data(mx)

    def go(q, v, u):
        return jax.lax.fori_loop(0, skip, lambda _, x: mjx.step(mx, x), d0.replace(qpos=q, qvel=v, ctrl=u)).qvel

    got = jax.jit(jax.vmap(go))(*(jnp.asarray(x, jnp.float32) for x in (qpos, qvel, ctrls)))
    return np.array(ref), np.asarray(jax.device_get(got))


def variants(native, qpos, qvel, act):
    import copy

    import mujoco

    ctrls = np.stack([np.asarray(native.actions_to_ctrl(a)) for a in act]).astype(np.float64)
    changes = {
        "as is (RK4, pyramidal cone)": lambda m: None,
        "Euler integrator": lambda m: setattr(m.opt, "integrator", mujoco.mjtIntegrator.mjINT_EULER),
        "no joint limits": lambda m: m.jnt_limited.__setitem__(slice(None), 0),
        "no contacts": lambda m: setattr(m.opt, "disableflags", m.opt.disableflags | mujoco.mjtDisableBit.mjDSBL_CONTACT),
        "frictionless contacts (condim 1)": lambda m: m.geom_condim.__setitem__(slice(None), 1),
        "geom margins 0": lambda m: m.geom_margin.__setitem__(slice(None), 0.0),
        "elliptic friction cone": lambda m: setattr(m.opt, "cone", mujoco.mjtCone.mjCONE_ELLIPTIC),
    }
    for name, change in changes.items():
        m = copy.deepcopy(native.model)
        change(m)
        ref, got = c_and_mjx_qvel(m, qpos, qvel, ctrls, native.task.frame_skip)
        row(name, got, ref)
        print(f"{'':34} states off by > 1e-3: {int((np.abs(got - ref).max(1) > 1e-3).sum())} of {len(ref)}", flush=True)


def main(argv):
    opts = dict(a.split("=", 1) for a in argv)
    n, seed = int(opts.get("STATES", 64)), int(opts.get("SEED", 0))
    if opts.get("X64") == "1":
        jax.config.update("jax_enable_x64", True)
    native = mamujoco.make("ant_2x4", physics="native")
    if opts.get("MODE") == "variants":
        qpos, qvel, act = trajectory(native, n, seed)
        print(f"ant_2x4: qvel after {native.task.frame_skip} steps, mj_step vs mjx.step (float32), {n} states, "
              f"one change to the model each")
        variants(native, qpos.astype(np.float64), qvel.astype(np.float64), act)
        return 0
    if opts.get("MODE") == "raw":
        qpos, qvel, act = trajectory(native, n, seed)
        cq, jq, cf, jf, ncon = raw(native, qpos.astype(np.float64), qvel.astype(np.float64), act,
                                   opts.get("X64") == "1")
        bits = 64 if opts.get("X64") == "1" else 32
        print(f"ant_2x4 raw: mj_step (float64) vs mjx.step (float{bits}), {native.task.frame_skip} steps "
              f"from {n} states; contacts per state (C) median {np.median(ncon):.0f}, max {ncon.max()}")
        row(f"qvel (float{bits})", jq, cq)
        row(f"cfrc_ext (float{bits})", jf, cf)
        with_contact = ncon > 0
        if with_contact.any() and (~with_contact).any():
            row("qvel, states with contacts", jq[with_contact], cq[with_contact])
            row("qvel, states without", jq[~with_contact], cq[~with_contact])
        return 0
    mjx_env = mamujoco.make("ant_2x4", physics="faithful")
    qpos, qvel, act = trajectory(native, n, seed)
    ref = one_step(native, qpos, qvel, act)
    got = one_step(mjx_env, qpos, qvel, act)
    print(f"ant_2x4, {n} states of a native random trajectory (seed {seed}); MJX 'faithful' vs native, one env step")
    row("qpos", got[0], ref[0])
    row("qvel", got[1], ref[1])
    for b in range(ref[2].shape[1]):
        row(f"cfrc_ext body {b} (raw)", got[2][:, b], ref[2][:, b])
    row("cfrc_ext all bodies, clipped [-1,1]", np.clip(got[2], -1, 1), np.clip(ref[2], -1, 1))
    sizes = native.obs_sizes
    for i in range(native.num_agents):
        row(f"obs agent {i}", got[3][:, i, :sizes[i]], ref[3][:, i, :sizes[i]])
    row("reward", got[4], ref[4])
    zero = np.all(ref[2] == 0, axis=-1)
    print(f"bodies with zero cfrc_ext on native: {zero.mean():.2f}; on MJX where native is zero: "
          f"max |f| {np.abs(got[2][zero]).max() if zero.any() else 0:.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
