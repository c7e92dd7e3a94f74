"""The Gymnasium `-v5` tasks that MaMuJoCo wraps: graphs, features, resets, rewards.

Each `Task` holds what differs between robots; `env.py` turns it into a jitted environment.
The per-task facts follow Gymnasium 1.4.0 (`gymnasium/envs/mujoco/*_v5.py`) and
Gymnasium-Robotics 1.4.2 (`multiagent_mujoco/obsk.py`); see docs/envs.md.

Physics features: `blocks(m, d)` returns named 1-D arrays computed from the MJX model/data after
a step; observations and the global state are gathers from their concatenation (see
`partitions.py`).
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Dict, Mapping, Tuple

import jax
import jax.numpy as jnp

from envs.mamujoco.native import DOF_FIELDS
from envs.mamujoco.partitions import Graph, Node, Slot

Blocks = Callable[..., Dict[str, jax.Array]]

HOPPER_QVEL_CLIP = 10.0
HOPPER_HEALTHY_Z = 0.7
HOPPER_HEALTHY_ANGLE = 0.2
HOPPER_HEALTHY_STATE = 100.0
REACHER_GOAL_RADIUS = 0.2
REACHER_QPOS_NOISE = 0.1
REACHER_QVEL_NOISE = 0.005


@dataclasses.dataclass(frozen=True)
class Task:
    """Static description of one robot task.

    Attributes:
      scenario: MaMuJoCo's scenario name ('HalfCheetah', ...).
      xml: model file in `envs/mamujoco/assets/`.
      frame_skip: physics steps per env step.
      episode_length: Gymnasium's TimeLimit.
      graph: MaMuJoCo graph and partitions.
      block_names: order of the feature blocks (sizes come from evaluating `blocks`).
      blocks: `(m, d) -> {name: [size]}` physics features after a step.
      global_slots: the single-agent observation, as slots.
      sample_reset: `(key, qpos0 [nq], qvel0 [nv]) -> (qpos, qvel)` Gymnasium's reset noise.
      reward: `(qpos_before [nq], d, ctrl [nu], dt) -> (reward [], unhealthy [] bool)`.
      progress: `(qpos_start [nq], d) -> []` the last episode feature (x displacement, or the
        fingertip distance for Reacher); `progress_name` names it.
      data_fields: the `mjData` fields besides qpos and qvel that `blocks`, `reward`, `carry`
        or `progress` read (`envs.mamujoco.native.BODY_FIELDS`, `DOF_FIELDS`): the native engine
        returns them after a step, and a reset state computes them (forward kinematics, the
        centre-of-mass quantities). `cfrc_ext`, which Gymnasium computes with
        `mj_rnePostConstraint` after `mj_step` (Ant, the Humanoids), is computed the same way
        on either engine (`post_constraint`).
      carry: `(d) -> [m]` a quantity of the physics data after a step that the next step's
        reward needs (Ant: the torso's x-y position as MuJoCo leaves it, one RK4 stage behind
        the state); `reward` then receives it in place of `qpos_before`. None: not needed.
    """

    scenario: str
    xml: str
    frame_skip: int
    episode_length: int
    graph: Graph
    block_names: Tuple[str, ...]
    blocks: Blocks
    global_slots: Tuple[Slot, ...]
    sample_reset: Callable
    reward: Callable
    progress: Callable
    progress_name: str
    data_fields: Tuple[str, ...] = ()
    carry: Callable | None = None

    @property
    def needs_kinematics(self) -> bool:
        """A reset state needs forward kinematics (the task reads body quantities)."""
        return bool(set(self.data_fields) - set(DOF_FIELDS))

    @property
    def post_constraint(self) -> bool:
        """The task reads `cfrc_ext`: `mj_rnePostConstraint` after the physics step."""
        return "cfrc_ext" in self.data_fields


def _span(block: str, start: int, stop: int) -> Tuple[Slot, ...]:
    return tuple((block, i) for i in range(start, stop))


def _uniform(key, shape, scale):
    return jax.random.uniform(key, shape, jnp.float32, -scale, scale)


def _uniform_reset(key, qpos0, qvel0, scale):
    """qpos and qvel each + U(-scale, scale) (the -v5 reset of Hopper, Walker2d, Humanoid)."""
    kq, kv = jax.random.split(key)
    return qpos0 + _uniform(kq, qpos0.shape, scale), qvel0 + _uniform(kv, qvel0.shape, scale)


def _x_velocity(qpos_before, d, dt):
    return (d.qpos[0] - qpos_before[0]) / dt


def _x_displacement(qpos_start, d):
    return d.qpos[0] - qpos_start[0]


def body_field(d, name):
    """A body field of native data or of `mjx.Data` (`cinert`, `cfrc_ext` sit in its `_impl`)."""
    impl = getattr(d, "_impl", None)
    return getattr(impl, name) if hasattr(impl, name) else getattr(d, name)


def cfrc_ext(d):
    """`[nbody, 6]` external forces of native data or of `mjx.Data` (kept in its `_impl`)."""
    return body_field(d, "cfrc_ext")


# ---------------------------------------------------------------- HalfCheetah
HALFCHEETAH_NOISE = 0.1
HALFCHEETAH_CTRL_COST = 0.1

_cheetah_joints = {
    name: Node(name, qpos=-6 + i, qvel=-6 + i, act=i)
    for i, name in enumerate(("bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot"))
}
_c = _cheetah_joints


def _cheetah_reset(key, qpos0, qvel0):
    kq, kv = jax.random.split(key)
    qpos = qpos0 + _uniform(kq, qpos0.shape, HALFCHEETAH_NOISE)
    qvel = qvel0 + HALFCHEETAH_NOISE * jax.random.normal(kv, qvel0.shape, jnp.float32)
    return qpos, qvel


def _cheetah_reward(qpos_before, d, ctrl, dt):
    reward = _x_velocity(qpos_before, d, dt) - HALFCHEETAH_CTRL_COST * jnp.sum(ctrl**2)
    return reward, jnp.zeros((), bool)


HALFCHEETAH = Task(
    scenario="HalfCheetah",
    xml="half_cheetah.xml",
    frame_skip=5,
    episode_length=1000,
    graph=Graph(
        edges=(("bfoot", "bshin"), ("bshin", "bthigh"), ("bthigh", "fthigh"),
               ("fthigh", "fshin"), ("fshin", "ffoot")),
        global_nodes=(
            Node("root_x", 0, 0, items={"qpos": ()}),
            Node("root_z", 1, 1),
            Node("root_y", 2, 2),
        ),
        partitions={
            "2x3": ((_c["bthigh"], _c["bshin"], _c["bfoot"]),
                    (_c["fthigh"], _c["fshin"], _c["ffoot"])),
            "6x1": tuple((_c[n],) for n in ("bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot")),
        },
        local_categories=(("qpos", "qvel"), ("qpos",)),
    ),
    block_names=("qpos", "qvel"),
    blocks=lambda m, d: {"qpos": d.qpos, "qvel": d.qvel},
    global_slots=_span("qpos", 1, 9) + _span("qvel", 0, 9),
    sample_reset=_cheetah_reset,
    reward=_cheetah_reward,
    progress=_x_displacement,
    progress_name="x_displacement",
)

# ---------------------------------------------------------------- Hopper
HOPPER_NOISE = 5e-3
HOPPER_CTRL_COST = 1e-3
HOPPER_HEALTHY_REWARD = 1.0


def _hopper_reset(key, qpos0, qvel0):
    kq, kv = jax.random.split(key)
    return (qpos0 + _uniform(kq, qpos0.shape, HOPPER_NOISE),
            qvel0 + _uniform(kv, qvel0.shape, HOPPER_NOISE))


def hopper_healthy(qpos, qvel):
    """Hopper-v5 `is_healthy`: z > 0.7, |angle| < 0.2, every qpos[2:], qvel in (-100, 100)."""
    state = jnp.concatenate([qpos[2:], qvel])
    ok_state = jnp.all(jnp.abs(state) < HOPPER_HEALTHY_STATE)
    ok_z = qpos[1] > HOPPER_HEALTHY_Z
    ok_angle = jnp.abs(qpos[2]) < HOPPER_HEALTHY_ANGLE
    return ok_state & ok_z & ok_angle


def forward_healthy_reward(healthy, bonus: float, ctrl_cost: float):
    """The -v5 reward of the walking robots (Hopper, Walker2d): forward x velocity + `bonus` *
    1[healthy] - `ctrl_cost` |a|^2, ending the episode when unhealthy. `healthy(d) -> [] bool`;
    `-> reward(qpos_before, d, ctrl, dt) -> (reward [], unhealthy [] bool)`."""

    def reward(qpos_before, d, ctrl, dt):
        ok = healthy(d)
        return (_x_velocity(qpos_before, d, dt) + bonus * ok - ctrl_cost * jnp.sum(ctrl**2)), ~ok

    return reward


_hopper_reward = forward_healthy_reward(lambda d: hopper_healthy(d.qpos, d.qvel),
                                        HOPPER_HEALTHY_REWARD, HOPPER_CTRL_COST)


HOPPER = Task(
    scenario="Hopper",
    xml="hopper.xml",
    frame_skip=4,
    episode_length=1000,
    graph=Graph(
        edges=(("foot_joint", "leg_joint"), ("leg_joint", "thigh_joint")),
        global_nodes=(
            Node("root_x", 0, 0, items={"qpos": ()}),
            Node("root_z", 1, 1),
            Node("root_y", 2, 2),
        ),
        partitions={
            "3x1": ((Node("thigh_joint", -3, -3, 0),), (Node("leg_joint", -2, -2, 1),),
                    (Node("foot_joint", -1, -1, 2),)),
        },
        local_categories=(("qpos", "qvel"), ("qpos",)),
    ),
    block_names=("qpos", "qvel"),
    # every velocity Hopper observes (local, global and single-agent) is clipped to +-10.
    blocks=lambda m, d: {"qpos": d.qpos,
                         "qvel": jnp.clip(d.qvel, -HOPPER_QVEL_CLIP, HOPPER_QVEL_CLIP)},
    global_slots=_span("qpos", 1, 6) + _span("qvel", 0, 6),
    sample_reset=_hopper_reset,
    reward=_hopper_reward,
    progress=_x_displacement,
    progress_name="x_displacement",
)

# ---------------------------------------------------------------- Swimmer
SWIMMER_NOISE = 0.1
SWIMMER_CTRL_COST = 1e-4


def _swimmer_reset(key, qpos0, qvel0):
    kq, kv = jax.random.split(key)
    return (qpos0 + _uniform(kq, qpos0.shape, SWIMMER_NOISE),
            qvel0 + _uniform(kv, qvel0.shape, SWIMMER_NOISE))


def _swimmer_reward(qpos_before, d, ctrl, dt):
    reward = _x_velocity(qpos_before, d, dt) - SWIMMER_CTRL_COST * jnp.sum(ctrl**2)
    return reward, jnp.zeros((), bool)


SWIMMER = Task(
    scenario="Swimmer",
    xml="swimmer.xml",
    frame_skip=4,
    episode_length=1000,
    graph=Graph(
        edges=(("rot2", "rot3"),),
        global_nodes=(Node("free_body_rot", 2, 2),),
        partitions={
            # MaMuJoCo's quirk: rot2 reports qvel[0] (the x slider) and qvel[3].
            "2x1": ((Node("rot2", -2, -2, 0, items={"qvel": (("qvel", 0), ("qvel", 3))}),),
                    (Node("rot3", -1, -1, 1, items={"qvel": (("qvel", 1), ("qvel", 4))}),)),
        },
        local_categories=(("qpos", "qvel"), ("qpos",)),
    ),
    block_names=("qpos", "qvel"),
    blocks=lambda m, d: {"qpos": d.qpos, "qvel": d.qvel},
    global_slots=_span("qpos", 2, 5) + _span("qvel", 0, 5),
    sample_reset=_swimmer_reset,
    reward=_swimmer_reward,
    progress=_x_displacement,
    progress_name="x_displacement",
)

# ---------------------------------------------------------------- Reacher
REACHER_FINGERTIP_BODY = 3
REACHER_TARGET_BODY = 4


def _reacher_reset(key, qpos0, qvel0):
    """Reacher-v5: arm qpos +-0.1, goal uniform in the disc of radius 0.2, arm qvel +-0.005."""
    kq, kr, ka, kv = jax.random.split(key, 4)
    qpos = qpos0 + _uniform(kq, qpos0.shape, REACHER_QPOS_NOISE)
    # uniform in the open disc, as Gymnasium's rejection sampling gives
    radius = REACHER_GOAL_RADIUS * jnp.sqrt(jax.random.uniform(kr, (), jnp.float32))
    angle = jax.random.uniform(ka, (), jnp.float32, 0.0, 2 * jnp.pi)
    goal = radius * jnp.stack([jnp.cos(angle), jnp.sin(angle)])
    qpos = qpos.at[-2:].set(goal)
    qvel = qvel0 + _uniform(kv, qvel0.shape, REACHER_QVEL_NOISE)
    return qpos, qvel.at[-2:].set(0.0)


def _fingertip_to_target(d):
    return d.xpos[REACHER_FINGERTIP_BODY] - d.xpos[REACHER_TARGET_BODY]


def _reacher_blocks(m, d):
    return {"qpos": d.qpos, "qvel": d.qvel, "sin": jnp.sin(d.qpos), "cos": jnp.cos(d.qpos),
            "tip": _fingertip_to_target(d)}


def _reacher_reward(qpos_before, d, ctrl, dt):
    reward = -jnp.linalg.norm(_fingertip_to_target(d)) - jnp.sum(ctrl**2)
    return reward, jnp.zeros((), bool)


REACHER = Task(
    scenario="Reacher",
    xml="reacher.xml",
    frame_skip=2,
    episode_length=50,
    graph=Graph(
        edges=(("joint0", "joint1"),),
        global_nodes=(Node("target_x", -2, -2, items={"qvel": ()}),
                      Node("target_y", -1, -1, items={"qvel": ()})),
        partitions={
            "2x1": ((Node("joint0", -4, -4, 0, items={"qpos": (("sin", -4), ("cos", -4))}),),
                    (Node("joint1", -3, -3, 1, items={"qpos": (("sin", -3), ("cos", -3)),
                                                      "fingertip_dist": _span("tip", 0, 3)}),)),
        },
        local_categories=(("qpos", "qvel", "fingertip_dist"), ("qpos",)),
    ),
    block_names=("qpos", "qvel", "sin", "cos", "tip"),
    blocks=_reacher_blocks,
    global_slots=(("cos", 0), ("cos", 1), ("sin", 0), ("sin", 1), ("qpos", 2), ("qpos", 3),
                  ("qvel", 0), ("qvel", 1), ("tip", 0), ("tip", 1)),
    sample_reset=_reacher_reset,
    reward=_reacher_reward,
    progress=lambda qpos_start, d: jnp.linalg.norm(_fingertip_to_target(d)),
    progress_name="final_distance",
    data_fields=("xpos",),
)


# ---------------------------------------------------------------- Walker2d
WALKER_NOISE = 5e-3
WALKER_CTRL_COST = 1e-3
WALKER_HEALTHY_REWARD = 1.0
WALKER_QVEL_CLIP = 10.0
WALKER_HEALTHY_Z = (0.8, 2.0)
WALKER_HEALTHY_ANGLE = (-1.0, 1.0)

_walker_joints = {
    name: Node(name, qpos=-6 + i, qvel=-6 + i, act=i)
    for i, name in enumerate(("thigh_joint", "leg_joint", "foot_joint", "thigh_left_joint",
                              "leg_left_joint", "foot_left_joint"))
}
_w = _walker_joints


def walker_healthy(qpos):
    """Walker2d-v5 `is_healthy`: 0.8 < z < 2 and -1 < angle < 1 (no state-range check)."""
    z, angle = qpos[1], qpos[2]
    return ((WALKER_HEALTHY_Z[0] < z) & (z < WALKER_HEALTHY_Z[1])
            & (WALKER_HEALTHY_ANGLE[0] < angle) & (angle < WALKER_HEALTHY_ANGLE[1]))


_walker_reward = forward_healthy_reward(lambda d: walker_healthy(d.qpos), WALKER_HEALTHY_REWARD,
                                        WALKER_CTRL_COST)


WALKER2D = Task(
    scenario="Walker2d",
    xml="walker2d_v5.xml",
    frame_skip=4,
    episode_length=1000,
    graph=Graph(
        edges=(("foot_joint", "leg_joint"), ("leg_joint", "thigh_joint"),
               ("foot_left_joint", "leg_left_joint"), ("leg_left_joint", "thigh_left_joint"),
               ("thigh_joint", "thigh_left_joint")),
        global_nodes=(
            Node("root_x", 0, 0, items={"qpos": ()}),
            Node("root_z", 1, 1),
            Node("root_y", 2, 2),
        ),
        partitions={
            "2x3": ((_w["foot_joint"], _w["leg_joint"], _w["thigh_joint"]),
                    (_w["foot_left_joint"], _w["leg_left_joint"], _w["thigh_left_joint"])),
        },
        local_categories=(("qpos", "qvel"), ("qpos",)),
    ),
    # MaMuJoCo's agents see raw velocities; the single-agent observation clips them to +-10
    block_names=("qpos", "qvel", "qvel_clip"),
    blocks=lambda m, d: {"qpos": d.qpos, "qvel": d.qvel,
                         "qvel_clip": jnp.clip(d.qvel, -WALKER_QVEL_CLIP, WALKER_QVEL_CLIP)},
    global_slots=_span("qpos", 1, 9) + _span("qvel_clip", 0, 9),
    sample_reset=lambda key, qpos0, qvel0: _uniform_reset(key, qpos0, qvel0, WALKER_NOISE),
    reward=_walker_reward,
    progress=_x_displacement,
    progress_name="x_displacement",
)

# ---------------------------------------------------------------- Ant
ANT_NOISE = 0.1
ANT_CTRL_COST = 0.5
ANT_CONTACT_COST = 5e-4
ANT_CONTACT_FORCE_RANGE = (-1.0, 1.0)
ANT_HEALTHY_REWARD = 1.0
ANT_HEALTHY_Z = (0.2, 1.0)
ANT_TORSO_BODY = 1
ANT_NBODY = 14


def _ant_contact_forces(d):
    return jnp.clip(cfrc_ext(d), *ANT_CONTACT_FORCE_RANGE)


def _ant_reset(key, qpos0, qvel0):
    """Ant-v5: qpos + U(+-0.1), qvel + 0.1 N(0, 1)."""
    kq, kv = jax.random.split(key)
    return (qpos0 + _uniform(kq, qpos0.shape, ANT_NOISE),
            qvel0 + ANT_NOISE * jax.random.normal(kv, qvel0.shape, jnp.float32))


def ant_healthy(qpos, qvel):
    """Ant-v5 `is_healthy`: a finite state and 0.2 <= torso z <= 1 (closed range)."""
    finite = jnp.all(jnp.isfinite(qpos)) & jnp.all(jnp.isfinite(qvel))
    return finite & (ANT_HEALTHY_Z[0] <= qpos[2]) & (qpos[2] <= ANT_HEALTHY_Z[1])


def _ant_torso_xy(d):
    return d.xpos[ANT_TORSO_BODY, :2]


def _ant_reward(xy_before, d, ctrl, dt):
    """Ant-v5: torso x velocity + 1[healthy] - 0.5|a|^2 - 5e-4 |clip(cfrc_ext, -1, 1)|^2."""
    healthy = ant_healthy(d.qpos, d.qvel)
    x_velocity = (_ant_torso_xy(d)[0] - xy_before[0]) / dt
    reward = (x_velocity + ANT_HEALTHY_REWARD * healthy - ANT_CTRL_COST * jnp.sum(ctrl**2)
              - ANT_CONTACT_COST * jnp.sum(_ant_contact_forces(d) ** 2))
    return reward, ~healthy


def _ant_cfrc(*bodies):
    return {"cfrc_ext": tuple(("cfrc", 6 * b + j) for b in bodies for j in range(6))}


# MaMuJoCo's Ant bodies: torso 1; legs (2, 3, 4), (5, 6, 7), (8, 9, 10), (11, 12, 13)
_ant_joints = {
    "hip1": Node("hip1", -8, -8, 2, items=_ant_cfrc(1, 2)),
    "ankle1": Node("ankle1", -7, -7, 3, items=_ant_cfrc(2, 3, 4)),
    "hip2": Node("hip2", -6, -6, 4, items=_ant_cfrc(1, 5)),
    "ankle2": Node("ankle2", -5, -5, 5, items=_ant_cfrc(5, 6, 7)),
    "hip3": Node("hip3", -4, -4, 6, items=_ant_cfrc(1, 8)),
    "ankle3": Node("ankle3", -3, -3, 7, items=_ant_cfrc(8, 9, 10)),
    "hip4": Node("hip4", -2, -2, 0, items=_ant_cfrc(1, 11)),
    "ankle4": Node("ankle4", -1, -1, 1, items=_ant_cfrc(11, 12, 13)),
}
_a = _ant_joints

ANT = Task(
    scenario="Ant",
    xml="ant.xml",
    frame_skip=5,
    episode_length=1000,
    graph=Graph(
        edges=(("ankle4", "hip4"), ("ankle1", "hip1"), ("ankle2", "hip2"), ("ankle3", "hip3"),
               ("hip4", "hip1", "hip2", "hip3")),
        global_nodes=(Node("root", 0, 0, items={"qpos": _span("qpos", 2, 7),
                                               "qvel": _span("qvel", 0, 6)}),),
        partitions={
            "2x4": ((_a["hip1"], _a["ankle1"], _a["hip2"], _a["ankle2"]),
                    (_a["hip3"], _a["ankle3"], _a["hip4"], _a["ankle4"])),
            "2x4d": ((_a["hip1"], _a["ankle1"], _a["hip4"], _a["ankle4"]),
                     (_a["hip2"], _a["ankle2"], _a["hip3"], _a["ankle3"])),
            "4x2": ((_a["hip1"], _a["ankle1"]), (_a["hip2"], _a["ankle2"]),
                    (_a["hip3"], _a["ankle3"]), (_a["hip4"], _a["ankle4"])),
        },
        local_categories=(("qpos", "qvel", "cfrc_ext"), ("qpos",)),
        dedup_categories=("cfrc_ext",),
    ),
    # every observed contact force is clipped to the contact-force range [-1, 1] (Ant-v5 default)
    block_names=("qpos", "qvel", "cfrc"),
    blocks=lambda m, d: {"qpos": d.qpos, "qvel": d.qvel,
                         "cfrc": _ant_contact_forces(d).reshape(-1)},
    global_slots=_span("qpos", 2, 15) + _span("qvel", 0, 14) + _span("cfrc", 6, 6 * ANT_NBODY),
    sample_reset=_ant_reset,
    reward=_ant_reward,
    progress=_x_displacement,
    progress_name="x_displacement",
    data_fields=("xpos", "cfrc_ext"),
    carry=_ant_torso_xy,
)

# ---------------------------------------------------------------- Humanoid, HumanoidStandup
HUMANOID_NOISE = 1e-2
HUMANOID_FORWARD_WEIGHT = 1.25
HUMANOID_HEALTHY_REWARD = 5.0
HUMANOID_CTRL_COST = 0.1
HUMANOID_CONTACT_COST = 5e-7
HUMANOID_CONTACT_COST_MAX = 10.0
HUMANOID_HEALTHY_Z = (1.0, 2.0)
STANDUP_UPH_WEIGHT = 1.0
STANDUP_CTRL_COST = 0.1
STANDUP_IMPACT_COST = 0.5e-6
STANDUP_IMPACT_COST_MAX = 10.0
HUMANOID_FRAME_SKIP = 5
HUMANOID_NBODY = 14
HUMANOID_DATA_FIELDS = ("subtree_com", "cinert", "cvel", "qfrc_actuator", "cfrc_ext")


def _humanoid_blocks(m, d):
    """Every feature a Humanoid agent or the -v5 observation reads, as flat blocks."""
    return {"qpos": d.qpos, "qvel": d.qvel, "cinert": body_field(d, "cinert").reshape(-1),
            "cvel": d.cvel.reshape(-1), "qfrc": d.qfrc_actuator,
            "cfrc": cfrc_ext(d).reshape(-1)}


def _mass_centre_xy(d):
    """Humanoid-v5's `mass_center`: the body-mass-weighted mean of `xipos`, which MuJoCo keeps as
    the world body's `subtree_com` (x, y)."""
    return d.subtree_com[0, :2]


def humanoid_healthy(qpos):
    """Humanoid-v5 `is_healthy`: 1 < torso z < 2 (open interval, as the code has it)."""
    return (HUMANOID_HEALTHY_Z[0] < qpos[2]) & (qpos[2] < HUMANOID_HEALTHY_Z[1])


def _humanoid_reward(xy_before, d, ctrl, dt):
    """Humanoid-v5: 1.25 x mass-centre x velocity + 5 1[healthy] - 0.1 |a|^2
    - min(5e-7 |cfrc_ext|^2, 10); the episode ends when unhealthy."""
    healthy = humanoid_healthy(d.qpos)
    x_velocity = (_mass_centre_xy(d)[0] - xy_before[0]) / dt
    contact = jnp.minimum(HUMANOID_CONTACT_COST * jnp.sum(cfrc_ext(d) ** 2),
                          HUMANOID_CONTACT_COST_MAX)
    reward = (HUMANOID_FORWARD_WEIGHT * x_velocity + HUMANOID_HEALTHY_REWARD * healthy
              - HUMANOID_CTRL_COST * jnp.sum(ctrl**2) - contact)
    return reward, ~healthy


def _standup_reward(qpos_before, d, ctrl, dt):
    """HumanoidStandup-v5: torso z / timestep - 0.1 |a|^2 - min(0.5e-6 |cfrc_ext|^2, 10) + 1
    (the physics timestep, not dt); no termination."""
    uph = STANDUP_UPH_WEIGHT * d.qpos[2] / (dt / HUMANOID_FRAME_SKIP)
    impact = jnp.minimum(STANDUP_IMPACT_COST * jnp.sum(cfrc_ext(d) ** 2),
                         STANDUP_IMPACT_COST_MAX)
    reward = uph - STANDUP_CTRL_COST * jnp.sum(ctrl**2) - impact + 1.0
    return reward, jnp.zeros((), bool)


def _humanoid_bodies(*bodies):
    """A Humanoid node's body categories: `cinert` (10 per body), `cvel`, `cfrc_ext` (6)."""
    return {"cinert": tuple(("cinert", 10 * b + j) for b in bodies for j in range(10)),
            "cvel": tuple(("cvel", 6 * b + j) for b in bodies for j in range(6)),
            "cfrc_ext": tuple(("cfrc", 6 * b + j) for b in bodies for j in range(6))}


def _humanoid_node(label, index, act, *bodies):
    """A Humanoid joint: qpos and qvel at `index` (from the end), its actuator force there too."""
    items = {"qfrc_actuator": (("qfrc", index),), **_humanoid_bodies(*bodies)}
    return Node(label, index, index, act, items=items)


# mamujoco_v1's bodies: torso 1, lwaist 2, pelvis 3, right thigh, shin, foot 4-6, left 7-9,
# right upper, lower arm 10-11, left 12-13; its joint labels and indices as it has them
# (abdomen_y reads qpos[-17], which the XML names abdomen_z)
_h = {n.label: n for n in (
    _humanoid_node("abdomen_y", -17, 0, 1, 2, 3),
    _humanoid_node("abdomen_z", -16, 1, 1, 2, 3),
    _humanoid_node("abdomen_x", -15, 2, 3, 4, 7),
    _humanoid_node("right_hip_x", -14, 3, 4, 5),
    _humanoid_node("right_hip_z", -13, 4, 4, 5),
    _humanoid_node("right_hip_y", -12, 5, 4, 5),
    _humanoid_node("right_knee", -11, 6, 5, 6),
    _humanoid_node("left_hip_x", -10, 7, 7, 8),
    _humanoid_node("left_hip_z", -9, 8, 7, 8),
    _humanoid_node("left_hip_y", -8, 9, 7, 8),
    _humanoid_node("left_knee", -7, 10, 8, 9),
    _humanoid_node("right_shoulder1", -6, 11, 1, 10, 11),
    _humanoid_node("right_shoulder2", -5, 12, 1, 10, 11),
    _humanoid_node("right_elbow", -4, 13, 11),
    _humanoid_node("left_shoulder1", -3, 14, 1, 12, 13),
    _humanoid_node("left_shoulder2", -2, 15, 1, 12, 13),
    _humanoid_node("left_elbow", -1, 16, 13),
)}

HUMANOID_GRAPH = Graph(
    edges=(("abdomen_x", "abdomen_y", "abdomen_z"),
           ("right_hip_x", "right_hip_y", "right_hip_z"),
           ("left_hip_x", "left_hip_y", "left_hip_z"),
           ("left_elbow", "left_shoulder1", "left_shoulder2"),
           ("right_elbow", "right_shoulder1", "right_shoulder2"),
           ("left_knee", "left_hip_x", "left_hip_y", "left_hip_z"),
           ("right_knee", "right_hip_x", "right_hip_y", "right_hip_z"),
           ("left_shoulder1", "left_shoulder2", "abdomen_x", "abdomen_y", "abdomen_z"),
           ("right_shoulder1", "right_shoulder2", "abdomen_x", "abdomen_y", "abdomen_z"),
           ("abdomen_x", "abdomen_y", "abdomen_z", "left_hip_x", "left_hip_y", "left_hip_z"),
           ("abdomen_x", "abdomen_y", "abdomen_z", "right_hip_x", "right_hip_y", "right_hip_z")),
    global_nodes=(Node("root", None, None, items={"qpos": _span("qpos", 2, 7),
                                                  "qvel": _span("qvel", 0, 6)}),),
    partitions={
        # mamujoco_v1's "9|8" (upper body, lower body), spelt shell-safe
        "9_8": (tuple(_h[n] for n in ("abdomen_x", "abdomen_y", "abdomen_z", "right_shoulder1",
                                      "right_shoulder2", "right_elbow", "left_shoulder1",
                                      "left_shoulder2", "left_elbow")),
                tuple(_h[n] for n in ("right_hip_x", "right_hip_y", "right_hip_z", "right_knee",
                                      "left_hip_x", "left_hip_y", "left_hip_z", "left_knee"))),
    },
    local_categories=(("qpos", "qvel", "cinert", "cvel", "qfrc_actuator", "cfrc_ext"), ("qpos",)),
    dedup_categories=("cinert", "cvel", "cfrc_ext"),
)
# the -v5 observation: qpos[2:], qvel, cinert[1:], cvel[1:], qfrc_actuator[6:], cfrc_ext[1:]
_HUMANOID_GLOBAL = (_span("qpos", 2, 24) + _span("qvel", 0, 23)
                    + _span("cinert", 10, 10 * HUMANOID_NBODY) + _span("cvel", 6, 6 * HUMANOID_NBODY)
                    + _span("qfrc", 6, 23) + _span("cfrc", 6, 6 * HUMANOID_NBODY))
_HUMANOID_BLOCKS = ("qpos", "qvel", "cinert", "cvel", "qfrc", "cfrc")


def _humanoid_reset(key, qpos0, qvel0):
    return _uniform_reset(key, qpos0, qvel0, HUMANOID_NOISE)


def _humanoid_task(scenario, xml, reward, progress, progress_name, carry=None) -> Task:
    """Humanoid and HumanoidStandup: one model layout, graph and observation; their own XML
    (the standing or the lying start), reward and episode feature."""
    return Task(scenario=scenario, xml=xml, frame_skip=HUMANOID_FRAME_SKIP, episode_length=1000,
                graph=HUMANOID_GRAPH, block_names=_HUMANOID_BLOCKS, blocks=_humanoid_blocks,
                global_slots=_HUMANOID_GLOBAL, sample_reset=_humanoid_reset, reward=reward,
                progress=progress, progress_name=progress_name,
                data_fields=HUMANOID_DATA_FIELDS, carry=carry)


HUMANOID = _humanoid_task("Humanoid", "humanoid.xml", _humanoid_reward, _x_displacement,
                          "x_displacement", carry=_mass_centre_xy)
HUMANOID_STANDUP = _humanoid_task("HumanoidStandup", "humanoidstandup.xml", _standup_reward,
                                  lambda qpos_start, d: d.qpos[2], "torso_height")

TASKS: Mapping[str, Task] = {
    "halfcheetah": HALFCHEETAH,
    "hopper": HOPPER,
    "swimmer": SWIMMER,
    "reacher": REACHER,
    "walker2d": WALKER2D,
    "ant": ANT,
    "humanoid": HUMANOID,
    "humanoidstandup": HUMANOID_STANDUP,
}
