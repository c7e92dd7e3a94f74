"""Native MuJoCo (the C engine `mamujoco_v1` runs) stepped from inside compiled JAX programs.

`NativePhysics.step(rows, ctrl)` is a `jax.pure_callback` around `mujoco.batch.Batch`: every
simulation of the call is loaded from its state row, stepped `frame_skip` times on a thread pool
(every core), and saved back. The state stays functional: everything the next step needs is in
`rows`, the float64 MuJoCo state carried bit-exactly as uint32 (two words per float64, so jax's
default float32 mode is enough), and the host keeps nothing between calls.

Under `vmap` (over envs, over seeds, or both) the callback sees every batched axis at once
(`vmap_method="broadcast_all"`) and flattens them into one engine call.

Row layout: MuJoCo's mjSTATE_INTEGRATION order up to the solver warm start, i.e.
`[time, qpos (nq), qvel (nv), act (na), history, qacc_warmstart (nv)]`; the rest of the
integration state (controls, applied forces, mocap, ...) is not carried: controls come from the
actions and nothing in these tasks writes the others.
"""
from __future__ import annotations

import copy
import os
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Dict, Tuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import batch as mj_batch

_S = mujoco.mjtState
# the carried prefix of a state row, in row order (mujoco.batch's row is mjSTATE_INTEGRATION)
CARRIED = (_S.mjSTATE_TIME, _S.mjSTATE_QPOS, _S.mjSTATE_QVEL, _S.mjSTATE_ACT, _S.mjSTATE_HISTORY,
           _S.mjSTATE_WARMSTART)


@struct.dataclass
class NativePhysicsState:
    """What a native env carries between steps (shapes for one env).

    Attributes:
      rows: `[2 * row_size]` uint32, the float64 state row's bits (see the module docstring).
      qpos: `[nq]` float32 copy of the row's qpos (observations, rewards, renderers).
      qvel: `[nv]` float32 copy of the row's qvel.
      qpos_start: `[nq]` qpos at the start of the episode (for the displacement feature).
    """

    rows: jax.Array
    qpos: jax.Array
    qvel: jax.Array
    qpos_start: jax.Array


@struct.dataclass
class NativeCarryState(NativePhysicsState):
    """`NativePhysicsState` of a task that carries a quantity of the last step's physics data
    to the next step (`Task.carry`: Ant's torso position as MuJoCo left it after the step).

    Attributes:
      before: `[m]` float32 `Task.carry` of the data after the last step (or of the reset state).
    """

    before: jax.Array


# the `mjData` fields a task may read after a step (`Task.data_fields`), by shape: `[nbody, w]`
# or `[nv]`
BODY_FIELDS = {"xpos": 3, "xipos": 3, "subtree_com": 3, "cinert": 10, "cvel": 6, "cfrc_ext": 6}
DOF_FIELDS = ("qfrc_actuator",)
POST_CONSTRAINT_FIELDS = ("cfrc_ext",)   # filled by `mj_rnePostConstraint`, not by `mj_step`


@struct.dataclass
class NativeData:
    """The fields of `mjx.Data` the tasks read, after a native step (float32).

    Body fields (`xpos`, `xipos`, `subtree_com` `[nbody, 3]`, `cinert` `[nbody, 10]`, `cvel`
    `[nbody, 6]`) and `qfrc_actuator` `[nv]` are as `mj_step` leaves them (and as Gymnasium reads
    them): computed by the forward pass of the last substep, i.e. they describe the state before
    it. `cfrc_ext` `[nbody, 6]`: `mj_rnePostConstraint`'s external forces after the step, as
    Gymnasium computes them (its `do_simulation` calls it after `mj_step`). A field the task does
    not read is None, except `xpos` (zeros).
    """

    qpos: jax.Array
    qvel: jax.Array
    xpos: jax.Array
    cfrc_ext: jax.Array | None = None
    xipos: jax.Array | None = None
    subtree_com: jax.Array | None = None
    cinert: jax.Array | None = None
    cvel: jax.Array | None = None
    qfrc_actuator: jax.Array | None = None


def field_shape(model: mujoco.MjModel, name: str) -> Tuple[int, ...]:
    """Shape of one env's `mjData` field `name` (one of `BODY_FIELDS` or `DOF_FIELDS`)."""
    if name in BODY_FIELDS:
        return (model.nbody, BODY_FIELDS[name])
    if name in DOF_FIELDS:
        return (model.nv,)
    raise ValueError(f"native physics does not return mjData.{name}; it returns "
                     f"{sorted(BODY_FIELDS) + list(DOF_FIELDS)}")


def f64_bits(x: jax.Array) -> jax.Array:
    """`[...]` float32 -> `[..., 2]` uint32: the little-endian words of `float64(x)`, exactly.

    Works without jax's x64 mode: float32 -> float64 only widens the exponent and appends zero
    mantissa bits. Subnormal float32 inputs (|x| < 1.2e-38) become signed zeros.
    """
    u = jax.lax.bitcast_convert_type(x.astype(jnp.float32), jnp.uint32)
    sign = u & jnp.uint32(0x80000000)
    exp = (u >> 23) & jnp.uint32(0xFF)
    mant = u & jnp.uint32(0x7FFFFF)
    exp64 = jnp.where(exp == 0xFF, jnp.uint32(0x7FF), exp + jnp.uint32(1023 - 127))
    hi = sign | (exp64 << 20) | (mant >> 3)
    lo = (mant & jnp.uint32(7)) << 29
    zero = exp == 0
    hi = jnp.where(zero, sign, hi)
    lo = jnp.where(zero, jnp.uint32(0), lo)
    return jnp.stack([lo, hi], axis=-1)


def available_threads() -> int:
    """CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


class NativePhysics:
    """One task's MuJoCo model behind a pure JAX step (see the module docstring).

    Args:
      model: the task's MjModel with the XML's own solver settings; copied, and MuJoCo's
        automatic reset on numerical blow-ups is switched off so that a blow-up shows as NaN
        (the env then ends the episode, as it does on MJX).
      frame_skip: physics steps per env step.
      fields: the `mjData` fields to return after a step besides qpos and qvel (`BODY_FIELDS`,
        `DOF_FIELDS`; `Task.data_fields`).
      nthread: engine threads; default every core this process may use.

    A task that reads `cfrc_ext` (Ant, the Humanoids) gets it after `mj_rnePostConstraint` on
    each simulation's data as `mj_step` left it. `mujoco.batch` offers no such call, so these
    tasks step one `MjData` per simulation on a pool of Python threads (MuJoCo releases the GIL
    inside `mj_step`); the state rows are the same.
    """

    def __init__(self, model: mujoco.MjModel, frame_skip: int, fields: Tuple[str, ...] = (),
                 nthread: int | None = None):
        if sys.byteorder != "little":
            raise RuntimeError("physics='native' carries float64 bits as little-endian words")
        self.model = copy.deepcopy(model)
        self.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
        self.frame_skip = int(frame_skip)
        self.fields = tuple(fields)
        self.shapes = {name: field_shape(self.model, name) for name in self.fields}
        self.post_constraint = any(f in POST_CONSTRAINT_FIELDS for f in self.fields)
        self.nthread = int(nthread or available_threads())
        probe = mj_batch.Batch(self.model, 1, nthread=1)
        offsets = {int(c): probe._component(c) for c in CARRIED}
        spans = [offsets[int(c)] for c in CARRIED]
        if any(start != sum(n for _, n in spans[:i]) for i, (start, _) in enumerate(spans)):
            raise RuntimeError(f"unexpected MuJoCo state-row layout {spans}")
        self.row_size = sum(n for _, n in spans)           # float64 entries carried
        self.qpos_slice = _slice(offsets[int(_S.mjSTATE_QPOS)])
        self.qvel_slice = _slice(offsets[int(_S.mjSTATE_QVEL)])
        self.warm_slice = _slice(offsets[int(_S.mjSTATE_WARMSTART)])
        self.ctrl_slice = _slice(probe._component(_S.mjSTATE_CTRL))
        if mujoco.mj_stateSize(self.model, int(_S.mjSTATE_PLUGIN)):
            raise NotImplementedError("physics='native' does not carry engine-plugin state")
        self.nq, self.nv, self.nu, self.nbody = (self.model.nq, self.model.nv, self.model.nu,
                                                 self.model.nbody)
        self._batches: Dict[int, Tuple[mj_batch.Batch, threading.Lock]] = {}
        self._cache_lock = threading.Lock()
        # the per-simulation path (post_constraint): the carried components, one MjData per thread
        self._spec = 0
        for c in CARRIED:
            self._spec |= int(c)
        if self.post_constraint:
            if mujoco.mj_stateSize(self.model, self._spec) != self.row_size:
                raise RuntimeError("carried state components are not a prefix of the row")
            self._datas = [mujoco.MjData(self.model) for _ in range(self.nthread)]
            self._pool = ThreadPoolExecutor(self.nthread) if self.nthread > 1 else None
            self._each_lock = threading.Lock()

    # ------------------------------------------------------------------ rows
    def rows_of(self, qpos: jax.Array, qvel: jax.Array,
                warmstart: jax.Array | None = None) -> jax.Array:
        """`[2 * row_size]` uint32 row of a state at time 0 (traceable; float32 inputs).

        The float32 values are widened to float64 exactly.
        """
        flat = jnp.zeros((self.row_size,), jnp.float32)
        flat = flat.at[self.qpos_slice].set(qpos.astype(jnp.float32))
        flat = flat.at[self.qvel_slice].set(qvel.astype(jnp.float32))
        if warmstart is not None:
            flat = flat.at[self.warm_slice].set(warmstart.astype(jnp.float32))
        return f64_bits(flat).reshape(-1)

    def rows_of_f64(self, qpos: np.ndarray, qvel: np.ndarray,
                    warmstart: np.ndarray | None = None) -> np.ndarray:
        """Host side, exact: `[..., 2 * row_size]` uint32 rows of float64 states `[..., nq]`,
        `[..., nv]` (e.g. a reference simulator's), to place in `NativePhysicsState.rows`."""
        qpos = np.asarray(qpos, np.float64)
        lead = qpos.shape[:-1]
        flat = np.zeros(lead + (self.row_size,), np.float64)
        flat[..., self.qpos_slice] = qpos
        flat[..., self.qvel_slice] = np.asarray(qvel, np.float64)
        if warmstart is not None:
            flat[..., self.warm_slice] = np.asarray(warmstart, np.float64)
        return np.ascontiguousarray(flat).view(np.uint32)

    # ------------------------------------------------------------------ stepping
    def step(self, rows: jax.Array, ctrl: jax.Array) -> Tuple[jax.Array, NativeData]:
        """`frame_skip` MuJoCo steps of one env (vmap for many): `rows [2 * row_size]` uint32,
        `ctrl [nu]` float32 -> `(rows, NativeData)`."""
        lead = rows.shape[:-1]
        out = (jax.ShapeDtypeStruct(rows.shape, jnp.uint32),
               jax.ShapeDtypeStruct(lead + (self.nq,), jnp.float32),
               jax.ShapeDtypeStruct(lead + (self.nv,), jnp.float32))
        out = out + tuple(jax.ShapeDtypeStruct(lead + self.shapes[f], jnp.float32)
                          for f in self.fields)
        host = self._host_step_each if self.post_constraint else self._host_step
        new_rows, qpos, qvel, *values = jax.pure_callback(
            host, out, rows, ctrl.astype(jnp.float32), vmap_method="broadcast_all")
        read = dict(zip(self.fields, values))
        if "xpos" not in read:
            read["xpos"] = jnp.zeros(lead + (self.nbody, 3), jnp.float32)
        return new_rows, NativeData(qpos=qpos, qvel=qvel, **read)

    def _batch(self, nsim: int) -> Tuple[mj_batch.Batch, threading.Lock]:
        with self._cache_lock:
            if nsim not in self._batches:
                b = mj_batch.Batch(self.model, nsim, nthread=min(self.nthread, nsim))
                b.reset()
                for f in self.fields:
                    b.bind(f)  # registered once: copied out after every call
                self._batches[nsim] = (b, threading.Lock())
            return self._batches[nsim]

    def _host_step(self, rows: np.ndarray, ctrl: np.ndarray):
        lead = rows.shape[:-1]
        n = int(np.prod(lead, dtype=np.int64))
        state = np.ascontiguousarray(rows).reshape(n, -1).view(np.float64)
        b, lock = self._batch(n)
        with lock:
            b.state[:, :self.row_size] = state
            b.state[:, self.ctrl_slice] = np.asarray(ctrl, np.float64).reshape(n, self.nu)
            try:
                b.step(nstep=self.frame_skip)
                failed = None
            except mj_batch.SimulationError as err:   # MuJoCo raised in some simulations
                failed = err.ids
            new = b.state[:, :self.row_size].copy()
            if failed is not None:   # NaN state: the env ends those episodes as blow-ups
                new[failed] = np.nan
            values = [b.bind(f).astype(np.float32) for f in self.fields]
        return self._outputs(rows, lead, new, values)

    def _outputs(self, rows, lead, new, values):
        """The callback's outputs: new rows, float32 qpos and qvel, the fields, shaped `lead`."""
        qpos = new[:, self.qpos_slice].astype(np.float32)
        qvel = new[:, self.qvel_slice].astype(np.float32)
        return ((new.view(np.uint32).reshape(rows.shape), qpos.reshape(lead + (self.nq,)),
                 qvel.reshape(lead + (self.nv,)))
                + tuple(v.reshape(lead + self.shapes[f]) for f, v in zip(self.fields, values)))

    def _host_step_each(self, rows: np.ndarray, ctrl: np.ndarray):
        """`_host_step` one `MjData` per simulation, with `mj_rnePostConstraint` after the step."""
        lead = rows.shape[:-1]
        n = int(np.prod(lead, dtype=np.int64))
        state = np.ascontiguousarray(rows).reshape(n, -1).view(np.float64)
        ctrl = np.asarray(ctrl, np.float64).reshape(n, self.nu)
        new = np.empty_like(state)
        values = [np.zeros((n,) + self.shapes[f], np.float32) for f in self.fields]

        def work(data, lo, hi):
            for i in range(lo, hi):
                mujoco.mj_setState(self.model, data, state[i], self._spec)
                data.ctrl[:] = ctrl[i]
                try:
                    mujoco.mj_step(self.model, data, nstep=self.frame_skip)
                    mujoco.mj_rnePostConstraint(self.model, data)
                except mujoco.FatalError:   # the env ends such an episode as a blow-up
                    new[i] = np.nan
                    continue
                mujoco.mj_getState(self.model, data, new[i], self._spec)
                for f, v in zip(self.fields, values):
                    v[i] = getattr(data, f)

        with self._each_lock:
            bounds = np.linspace(0, n, len(self._datas) + 1).astype(int)
            jobs = [(d, lo, hi) for d, lo, hi in zip(self._datas, bounds[:-1], bounds[1:])
                    if hi > lo]
            if self._pool is None or len(jobs) == 1:
                for job in jobs:
                    work(*job)
            else:
                for f in [self._pool.submit(work, *job) for job in jobs]:
                    f.result()
        return self._outputs(rows, lead, new, values)


def _slice(component: Tuple[int, int]) -> slice:
    """A `(start, size)` state component as a slice of the row."""
    start, size = component
    return slice(start, start + size)
