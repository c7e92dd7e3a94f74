"""Multi-agent MuJoCo environment (the `EnvState` contract of `envs/core.py`), on two engines.

One env step = `frame_skip` physics steps of the Gymnasium model, then reward, termination,
observations (one static gather from a small physics feature vector) and an auto-reset that
selects between the stepped state and a freshly drawn reset state with `jnp.where`.

Physics backends (`physics=`):
  "native"    the MuJoCo C engine itself (float64, the XML's solver), called from inside the
              compiled program through `envs/mamujoco/native.py`; carries the float64 state
              bit-exactly, so trajectories are MaMuJoCo's.
  "faithful", "fast", "fastest"   MJX (float32) with the XML's solver settings or fewer solver
              iterations (`PHYSICS_PRESETS`); carries `qpos`, `qvel` and the warm start.
  "auto"      (default) native on a CPU backend, MJX "fast" on GPU/TPU.
"""
from __future__ import annotations

import copy
import os
from typing import Dict, Tuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from envs.core import EnvState, agent_ids, select_tree, unknown_name, update_episode_metrics
from envs.mamujoco.native import NativeCarryState, NativePhysics, NativePhysicsState
from envs.mamujoco.partitions import action_slots, agent_slots, padded_index, slot_index
from envs.mamujoco.quiet import import_mjx, model_from_xml_path
from envs.mamujoco.tasks import REACHER_FINGERTIP_BODY, REACHER_TARGET_BODY, Task

mjx = import_mjx()   # without the 'Failed to import warp' lines (envs/mamujoco/quiet.py)

ASSETS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets")

# physics presets: (solver iterations, line-search iterations); None keeps the XML's settings.
PHYSICS_PRESETS: Dict[str, Tuple[int, int] | None] = {
    "faithful": None,
    "fast": (4, 8),
    "fastest": (1, 4),
}
NATIVE = "native"
AUTO = "auto"
PHYSICS_CHOICES = (AUTO, NATIVE) + tuple(PHYSICS_PRESETS)
DEFAULT_PHYSICS = AUTO
ACCELERATOR_PHYSICS = "fast"  # what "auto" picks on GPU/TPU
REWARD_MODES = ("dense", "sparse")


def resolve_physics(physics: str, backend: str | None = None) -> str:
    """The backend or preset `physics` stands for: "auto" -> "native" on a CPU jax backend, the
    MJX "fast" preset elsewhere. Raises UnknownNameError for a name not in PHYSICS_CHOICES."""
    if physics not in PHYSICS_CHOICES:
        raise unknown_name("physics backend", physics, PHYSICS_CHOICES)
    if physics != AUTO:
        return physics
    backend = backend or jax.default_backend()
    return NATIVE if backend == "cpu" else ACCELERATOR_PHYSICS


@struct.dataclass
class PhysicsState:
    """What an env carries between steps (shapes for one env).

    Attributes:
      qpos: `[nq]`; qvel: `[nv]`; warmstart: `[nv]` the solver's warm start (`qacc_warmstart`).
      qpos_start: `[nq]` qpos at the start of the episode (for the displacement feature).
    """

    qpos: jax.Array
    qvel: jax.Array
    warmstart: jax.Array
    qpos_start: jax.Array


@struct.dataclass
class CarryPhysicsState(PhysicsState):
    """`PhysicsState` of a task with `Task.carry` (Ant): `before` `[m]` is the carried quantity
    of the data after the last step (or of the reset state). Tasks without `carry` keep the
    plain `PhysicsState`, so their state (and checkpoints) have the same structure as before."""

    before: jax.Array


def load_model(task: Task, physics: str) -> mujoco.MjModel:
    """The task's MuJoCo model with the solver settings of a physics preset (native: the XML's)."""
    physics = resolve_physics(physics)
    model = model_from_xml_path(os.path.join(ASSETS, task.xml))
    preset = PHYSICS_PRESETS.get(physics)
    if preset is not None:
        model.opt.iterations, model.opt.ls_iterations = preset
    return model


def mjx_solvable(model: mujoco.MjModel) -> mujoco.MjModel:
    """`model` as MJX can take it: MJX has no PGS solver (the Humanoids' XML asks for it), so a
    PGS model becomes a copy with MJX's Newton solver (its iteration counts kept). The native
    engine keeps the XML's solver; MJX's Humanoid is therefore not MuJoCo's (docs/envs.md)."""
    if model.opt.solver != mujoco.mjtSolver.mjSOL_PGS:
        return model
    model = copy.deepcopy(model)
    model.opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
    return model


class MaMuJoCoEnv:
    """A MaMuJoCo task on native MuJoCo or MJX. Build with `envs.mamujoco.make(name, **overrides)`.

    Static attributes follow `envs.core.Env`; in addition `model` (MjModel), `mjx_model`,
    `partition`, `agent_obsk`, `reward_mode`, `physics` (resolved: "native" or an MJX preset,
    never "auto"), `native` (the NativePhysics, or None on MJX), `dt`.
    """

    discrete = False

    def __init__(self, name: str, task: Task, partition: str, agent_obsk: int = 1,
                 reward: str = "dense", physics: str = DEFAULT_PHYSICS,
                 episode_length: int | None = None):
        if reward not in REWARD_MODES:
            raise unknown_name("reward mode", reward, REWARD_MODES)
        if partition not in task.graph.partitions:
            raise unknown_name(f"{task.scenario} partition", partition, task.graph.partitions)
        if agent_obsk < 0:
            raise ValueError(f"agent_obsk must be >= 0, got {agent_obsk}")
        self.name, self.task, self.partition = name, task, partition
        self.agent_obsk, self.reward_mode = int(agent_obsk), reward
        self.physics = resolve_physics(physics)
        self.episode_length = int(episode_length or task.episode_length)
        if self.episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {episode_length}")

        self.model = load_model(task, physics)
        self.mjx_model = mjx.put_model(mjx_solvable(self.model))
        self.native = (NativePhysics(self.model, task.frame_skip, task.data_fields)
                       if self.physics == NATIVE else None)
        self.dt = float(self.model.opt.timestep * task.frame_skip)
        self._data0 = mjx.make_data(self.mjx_model).replace(time=jnp.zeros((), jnp.float32))
        self.qpos0 = jnp.asarray(self.model.qpos0, jnp.float32)
        self.qvel0 = jnp.zeros((self.model.nv,), jnp.float32)
        self._check_bodies()

        agents = task.graph.partitions[partition]
        self.num_agents = len(agents)
        self.action_sizes = tuple(len(a) for a in agents)
        self.action_size = max(self.action_sizes)
        self.num_actions = self.action_size
        owners = action_slots(agents)
        if len(owners) != self.model.nu:
            raise ValueError(f"{name}: partition drives {len(owners)} of {self.model.nu} actuators")
        # ctrl[j] = actions.reshape(-1)[_act_index[j]]
        self._act_index = np.asarray([i * self.action_size + j for i, j in owners], np.int32)
        self._ctrl_low = jnp.asarray(self.model.actuator_ctrlrange[:, 0], jnp.float32)
        self._ctrl_high = jnp.asarray(self.model.actuator_ctrlrange[:, 1], jnp.float32)
        # [N, action_size] control range of every agent's action entries (padding unbounded): the
        # env clips actions to it (training diagnostics read it: `policy/action_sat`)
        self.action_low = np.full((self.num_agents, self.action_size), -np.inf, np.float32)
        self.action_high = np.full((self.num_agents, self.action_size), np.inf, np.float32)
        for act, (i, j) in enumerate(owners):
            self.action_low[i, j], self.action_high[i, j] = self.model.actuator_ctrlrange[act]

        sizes = jax.eval_shape(lambda d: task.blocks(self.mjx_model, d), self._data0)
        offsets, start = {}, 0
        for block in task.block_names:
            offsets[block] = (start, sizes[block].shape[0])
            start += sizes[block].shape[0]
        self._zero_slot = start  # a trailing 0 in the feature vector, for padding
        rows = [slot_index(agent_slots(task.graph, a, self.agent_obsk), offsets) for a in agents]
        self.obs_sizes = tuple(len(r) for r in rows)
        self._obs_index = padded_index(rows, max(self.obs_sizes), self._zero_slot)
        self.obs_size = max(self.obs_sizes) + self.num_agents
        self._global_index = slot_index(task.global_slots, offsets)
        self.state_size = len(self._global_index)
        self.feature_names = ("episode_return", "episode_length", task.progress_name)
        self.num_features = len(self.feature_names)

    def _check_bodies(self):
        """The Reacher reward reads bodies by index: check them against the model's names."""
        if self.task.scenario == "Reacher":
            ids = (mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "fingertip"),
                   mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "target"))
            if ids != (REACHER_FINGERTIP_BODY, REACHER_TARGET_BODY):
                raise ValueError(f"reacher.xml: fingertip/target bodies are {ids}")

    def __repr__(self):
        return (f"MaMuJoCoEnv({self.name!r}, agents={self.num_agents}, obs_sizes={self.obs_sizes},"
                f" physics={self.physics!r}, reward={self.reward_mode!r}, k={self.agent_obsk})")

    # ------------------------------------------------------------------ observations
    def _features(self, d: mjx.Data) -> jax.Array:
        """`[F + 1]` concatenated physics feature blocks and a trailing zero."""
        blocks = self.task.blocks(self.mjx_model, d)
        parts = [blocks[b].astype(jnp.float32) for b in self.task.block_names]
        return jnp.concatenate(parts + [jnp.zeros((1,), jnp.float32)])

    def observe(self, d: mjx.Data) -> Tuple[jax.Array, jax.Array]:
        """`(obs [N, obs_size], global_state [state_size])` of the physics data `d`."""
        f = self._features(d)
        obs = jnp.concatenate([f[self._obs_index], agent_ids(self.num_agents)], axis=1)
        return obs, f[self._global_index]

    def data_of(self, qpos: jax.Array, qvel: jax.Array) -> mjx.Data:
        """`mjx.Data` of a physical state, with the parts of MuJoCo's forward pass that the
        task's `data_fields` need (what Gymnasium's reset reads after `mj_forward`): forward
        kinematics for body positions, `com_pos` for `subtree_com` and `cinert`, `com_vel` for
        `cvel`. `qfrc_actuator` and `cfrc_ext` stay 0, as after a reset (no control, and
        `mj_forward` does not run `mj_rnePostConstraint`)."""
        qpos = qpos.astype(jnp.float32)
        d = self._data0.replace(qpos=qpos, qvel=qvel.astype(jnp.float32))
        fields = set(self.task.data_fields)
        if self.task.needs_kinematics:
            # mjx.kinematics writes free joints' normalised quaternions into qpos; MuJoCo's
            # mj_forward leaves qpos as it is (Ant's reset noise unnormalises the quaternion)
            d = mjx.kinematics(self.mjx_model, d)
            if fields & {"subtree_com", "cinert", "cvel"}:
                d = mjx.com_pos(self.mjx_model, d)
            if "cvel" in fields:
                d = mjx.com_vel(self.mjx_model, d)
            d = d.replace(qpos=qpos)
        return d

    def observe_qpos_qvel(self, qpos: jax.Array, qvel: jax.Array) -> Tuple[jax.Array, jax.Array]:
        """Observations of a physical state."""
        return self.observe(self.data_of(qpos, qvel))

    # ------------------------------------------------------------------ physics
    def actions_to_ctrl(self, actions: jax.Array) -> jax.Array:
        """`[N, action_size]` agent actions -> `[nu]` clipped single-agent controls."""
        flat = actions.astype(jnp.float32).reshape(-1)[self._act_index]
        return jnp.clip(flat, self._ctrl_low, self._ctrl_high)

    def physics_step(self, phys: PhysicsState, ctrl: jax.Array) -> mjx.Data:
        """`frame_skip` MJX steps from `phys` under `ctrl`; returns the final `mjx.Data`."""
        d = self._data0.replace(qpos=phys.qpos, qvel=phys.qvel, qacc_warmstart=phys.warmstart,
                                ctrl=ctrl)

        def substep(d, _):
            d = mjx.step(self.mjx_model, d)
            return d.replace(time=d.time.astype(jnp.float32)), None

        d, _ = jax.lax.scan(substep, d, None, length=self.task.frame_skip)
        if self.task.post_constraint:   # cfrc_ext, as Gymnasium's mj_rnePostConstraint
            d = mjx.rne_postconstraint(self.mjx_model, d)
        return d

    # ------------------------------------------------------------------ episodes
    def _start(self, key: jax.Array, qpos: jax.Array, qvel: jax.Array) -> EnvState:
        qpos, qvel = qpos.astype(jnp.float32), qvel.astype(jnp.float32)
        d = self.data_of(qpos, qvel)
        obs, gstate = self.observe(d)
        if self.native is not None:
            phys = NativePhysicsState(rows=self.native.rows_of(qpos, qvel), qpos=qpos, qvel=qvel,
                                      qpos_start=qpos)
        else:
            phys = PhysicsState(qpos=qpos, qvel=qvel, warmstart=jnp.zeros_like(qvel),
                                qpos_start=qpos)
        phys = self._with_carry(phys, d)
        false = jnp.zeros((), bool)
        return EnvState(
            obs=obs, global_state=gstate, reward=jnp.zeros((), jnp.float32),
            terminated=false, truncated=false, final_obs=obs, final_global_state=gstate,
            avail_actions=jnp.ones((self.num_agents, self.action_size), bool),
            features=jnp.zeros((self.num_features,), jnp.float32),
            metrics={"episode_return": jnp.zeros((), jnp.float32),
                     "episode_length": jnp.zeros((), jnp.int32),
                     "nan_reset": jnp.zeros((), jnp.float32)},
            internal=phys, key=key)

    def reset(self, key: jax.Array) -> EnvState:
        """A new episode with Gymnasium's reset noise."""
        key, sub = jax.random.split(key)
        qpos, qvel = self.task.sample_reset(sub, self.qpos0, self.qvel0)
        return self._start(key, qpos, qvel)

    def reset_to(self, key: jax.Array, qpos: jax.Array, qvel: jax.Array) -> EnvState:
        """A new episode from the physical state (`qpos [nq]`, `qvel [nv]`)."""
        return self._start(key, jnp.asarray(qpos), jnp.asarray(qvel))

    def _with_carry(self, phys, d):
        """`phys` with the task's carried quantity of the data `d` (tasks with `Task.carry`)."""
        if self.task.carry is None:
            return phys
        cls = NativeCarryState if isinstance(phys, NativePhysicsState) else CarryPhysicsState
        fields = {f: getattr(phys, f) for f in phys.__dataclass_fields__ if f != "before"}
        return cls(**fields, before=self.task.carry(d).astype(jnp.float32))

    def advance(self, phys, ctrl: jax.Array):
        """`frame_skip` physics steps of either backend: `-> (stepped internal state, data)`,
        where `data` has the `mjx.Data` fields the tasks read (`qpos`, `qvel`, `xpos`)."""
        if self.native is not None:
            rows, d = self.native.step(phys.rows, ctrl)
            return self._with_carry(NativePhysicsState(rows=rows, qpos=d.qpos, qvel=d.qvel,
                                                       qpos_start=phys.qpos_start), d), d
        d = self.physics_step(phys, ctrl)
        return self._with_carry(PhysicsState(qpos=d.qpos, qvel=d.qvel, warmstart=d.qacc_warmstart,
                                             qpos_start=phys.qpos_start), d), d

    def step(self, state: EnvState, actions: jax.Array) -> EnvState:
        """One env step for `actions [N, action_size]`, auto-resetting when the episode ends."""
        phys = state.internal
        ctrl = self.actions_to_ctrl(actions)
        stepped, d = self.advance(phys, ctrl)
        before = phys.qpos if self.task.carry is None else phys.before
        dense, unhealthy = self.task.reward(before, d, ctrl, self.dt)
        obs, gstate = self.observe(d)

        finite = jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))
        finite = finite & jnp.all(jnp.isfinite(obs)) & jnp.isfinite(dense)
        nan = ~finite
        # a blown-up step ends the episode: no reward, and the last finite observation
        dense = jnp.where(nan, 0.0, dense).astype(jnp.float32)
        obs = jnp.where(nan, state.obs, obs)
        gstate = jnp.where(nan, state.global_state, gstate)
        terminated = unhealthy | nan

        metrics = update_episode_metrics(state, dense, terminated)
        truncated = metrics["episode_length"] >= self.episode_length
        done = terminated | truncated
        progress = jnp.where(nan, 0.0, self.task.progress(phys.qpos_start, d))
        features = jnp.stack([metrics["episode_return"],
                              metrics["episode_length"].astype(jnp.float32),
                              progress.astype(jnp.float32)])
        reward = dense if self.reward_mode == "dense" else jnp.where(
            done, metrics["episode_return"], 0.0)
        metrics["nan_reset"] = nan.astype(jnp.float32)

        key, sub = jax.random.split(state.key)
        fresh = self.reset(sub)
        internal = select_tree(done, fresh.internal, stepped)
        return EnvState(
            obs=jnp.where(done, fresh.obs, obs),
            global_state=jnp.where(done, fresh.global_state, gstate),
            reward=reward.astype(jnp.float32), terminated=terminated, truncated=truncated,
            final_obs=obs, final_global_state=gstate, avail_actions=state.avail_actions,
            features=features, metrics=metrics, internal=internal, key=key)
