"""The four Gymnasium `-v5` tasks that MaMuJoCo wraps: graphs, features, resets, rewards.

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
      needs_kinematics: features read body positions, so a reset state needs forward kinematics.
      progress: `(qpos_start [nq], d) -> []` the last episode feature (x displacement, or the
        fingertip distance for Reacher); `progress_name` names it.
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
    needs_kinematics: bool
    progress: Callable
    progress_name: str


def _span(block: str, start: int, stop: int) -> Tuple[Slot, ...]:
    return tuple((block, i) for i in range(start, stop))


def _uniform(key, shape, scale):
    return jax.random.uniform(key, shape, jnp.float32, -scale, scale)


def _x_velocity(qpos_before, d, dt):
    return (d.qpos[0] - qpos_before[0]) / dt


def _x_displacement(qpos_start, d):
    return d.qpos[0] - qpos_start[0]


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
    needs_kinematics=False,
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


def _hopper_reward(qpos_before, d, ctrl, dt):
    healthy = hopper_healthy(d.qpos, d.qvel)
    reward = (_x_velocity(qpos_before, d, dt) + HOPPER_HEALTHY_REWARD * healthy
              - HOPPER_CTRL_COST * jnp.sum(ctrl**2))
    return reward, ~healthy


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
    needs_kinematics=False,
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
    needs_kinematics=False,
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
    needs_kinematics=True,
    progress=lambda qpos_start, d: jnp.linalg.norm(_fingertip_to_target(d)),
    progress_name="final_distance",
)

TASKS: Mapping[str, Task] = {
    "halfcheetah": HALFCHEETAH,
    "hopper": HOPPER,
    "swimmer": SWIMMER,
    "reacher": REACHER,
}
