"""Two tiny cooperative tasks obeying the env contract (`envs/core.py`), for fast trainer tests.

Two agents on a line, each at position `x_i` in `[-POS_LIMIT, POS_LIMIT]`, must bring their mean
position onto a random target. Each agent sees its own position, the team's signed error and the
time, plus its one-hot id; the critic sees both positions, the target and the time.

    dense reward   r_t = -|mean(x_{t+1}) - target|
    terminated     the error falls below SUCCESS_RADIUS (no bootstrapping)
    truncated      `episode_length` steps without success (bootstrap from `final_obs`)
    sparse reward  the episode's dense return, paid at the step that ends the episode

`toy_continuous`: agent 0 moves by `STEP * (tanh(a_00) + tanh(a_01)) / 2` (two action entries),
every other agent by `STEP * tanh(a_i0)` (one entry; the second is padding), so the padded-action
path is exercised. `num_agents` (default 2) may be 1 (e.g. to compare advantage streams). `toy_discrete`: actions {0: left, 1: stay, 2: right}; moving past the wall is masked in
`avail_actions`. Features: `[final_error, length / episode_length]`.
"""
from __future__ import annotations

from typing import Dict, Tuple

import jax
import jax.numpy as jnp

from envs.core import EnvState, Option, agent_ids, check_overrides, unknown_name, update_episode_metrics

NAMES: Tuple[str, ...] = ("toy_continuous", "toy_discrete")
ALIASES = {}

DEFAULT_NUM_AGENTS = 2
POS_LIMIT = 2.0
STEP = 0.25
SUCCESS_RADIUS = 0.05
DEFAULT_EPISODE_LENGTH = 16
NUM_ACTIONS_DISCRETE = 3
LOCAL_OBS = 3  # own position, team error, time fraction


class ToyEnv:
    """Two-agent line task; see the module docstring."""

    num_features = 2
    feature_names = ("final_error", "length_fraction")

    def __init__(self, name: str, reward: str = "dense", episode_length: int = DEFAULT_EPISODE_LENGTH,
                 num_agents: int = DEFAULT_NUM_AGENTS):
        if name not in NAMES:
            raise unknown_name("toy task", name, NAMES)
        if reward not in ("dense", "sparse"):
            raise ValueError(f"reward must be 'dense' or 'sparse', got {reward!r}")
        if num_agents < 1:
            raise ValueError(f"num_agents must be >= 1, got {num_agents}")
        self.name = name
        self.num_agents = int(num_agents)
        self.reward_mode = reward
        self.episode_length = int(episode_length)
        self.discrete = name == "toy_discrete"
        n = self.num_agents
        self.obs_size = LOCAL_OBS + n
        self.obs_sizes = (self.obs_size,) * n
        self.state_size = n + 2
        if self.discrete:
            self.action_size, self.action_sizes, self.num_actions = 1, (1,) * n, NUM_ACTIONS_DISCRETE
        else:
            self.action_size, self.action_sizes, self.num_actions = 2, (2,) + (1,) * (n - 1), 2

    # -- private helpers ---------------------------------------------------------------------
    def _error(self, pos, target):
        return jnp.mean(pos) - target

    def _obs(self, pos, target, t):
        err = self._error(pos, target)
        time = t / self.episode_length
        local = jnp.stack([pos, jnp.full_like(pos, err), jnp.full_like(pos, time)], axis=1)
        return jnp.concatenate([local, agent_ids(self.num_agents)], axis=1)

    def _global(self, pos, target, t):
        return jnp.concatenate([pos, jnp.stack([target, t / self.episode_length])])

    def _avail(self, pos):
        if not self.discrete:
            return jnp.ones((self.num_agents, self.action_size), bool)
        left = pos > -POS_LIMIT + 1e-6
        right = pos < POS_LIMIT - 1e-6
        return jnp.stack([left, jnp.ones_like(left), right], axis=1)

    def _moves(self, actions):
        if self.discrete:
            return STEP * (actions.astype(jnp.float32) - 1.0)
        a = jnp.tanh(actions)
        first = 0.5 * (a[0, 0] + a[0, 1])
        return STEP * jnp.concatenate([first[None], a[1:, 0]])

    def _fresh(self, key):
        key_pos, key_target = jax.random.split(key)
        pos = jax.random.uniform(key_pos, (self.num_agents,), minval=-1.0, maxval=1.0)
        target = jax.random.uniform(key_target, (), minval=-1.0, maxval=1.0)
        return pos, target

    # -- contract ----------------------------------------------------------------------------
    def reset(self, key: jax.Array) -> EnvState:
        key, key_reset = jax.random.split(key)
        pos, target = self._fresh(key_reset)
        t = jnp.zeros((), jnp.int32)
        obs, gs = self._obs(pos, target, t), self._global(pos, target, t)
        zero = jnp.zeros((), jnp.float32)
        return EnvState(
            obs=obs, global_state=gs, reward=zero, terminated=jnp.array(False),
            truncated=jnp.array(False), final_obs=obs, final_global_state=gs,
            avail_actions=self._avail(pos), features=jnp.zeros((self.num_features,)),
            metrics={"episode_return": zero, "episode_length": jnp.zeros((), jnp.int32)},
            internal={"pos": pos, "target": target, "t": t}, key=key,
        )

    def step(self, state: EnvState, actions: jax.Array) -> EnvState:
        pos, target = state.internal["pos"], state.internal["target"]
        t = state.internal["t"] + 1
        pos = jnp.clip(pos + self._moves(actions), -POS_LIMIT, POS_LIMIT)
        error = jnp.abs(self._error(pos, target))
        dense = -error
        terminated = error < SUCCESS_RADIUS
        truncated = jnp.logical_and(t >= self.episode_length, jnp.logical_not(terminated))
        done = jnp.logical_or(terminated, truncated)
        metrics = update_episode_metrics(state, dense, done)
        reward = dense if self.reward_mode == "dense" else jnp.where(done, metrics["episode_return"], 0.0)
        reached_obs, reached_gs = self._obs(pos, target, t), self._global(pos, target, t)
        features = jnp.stack([error, t / self.episode_length])

        key, key_reset = jax.random.split(state.key)
        new_pos, new_target = self._fresh(key_reset)
        zero_t = jnp.zeros((), jnp.int32)
        pos_next = jnp.where(done, new_pos, pos)
        target_next = jnp.where(done, new_target, target)
        t_next = jnp.where(done, zero_t, t)
        return EnvState(
            obs=jnp.where(done, self._obs(new_pos, new_target, zero_t), reached_obs),
            global_state=jnp.where(done, self._global(new_pos, new_target, zero_t), reached_gs),
            reward=reward.astype(jnp.float32), terminated=terminated, truncated=truncated,
            final_obs=reached_obs, final_global_state=reached_gs,
            avail_actions=self._avail(pos_next), features=features, metrics=metrics,
            internal={"pos": pos_next, "target": target_next, "t": t_next}, key=key,
        )


# the options of `make` (envs.core.Option)
OPTIONS: Dict[str, Option] = {
    "reward": Option("choice", choices=("dense", "sparse")),
    "episode_length": Option("whole", low=1),
    "num_agents": Option("whole", low=1),
}


def check_options(name: str, **overrides) -> None:
    """Check every override against `OPTIONS` without building anything (envs.core.OptionError)."""
    check_overrides(name, overrides, OPTIONS)


def make(name: str, **overrides) -> ToyEnv:
    """Build a toy task; overrides: `reward` ('dense' | 'sparse'), `episode_length`, `num_agents`."""
    check_options(name, **overrides)
    return ToyEnv(name, **overrides)
