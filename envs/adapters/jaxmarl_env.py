"""JaxMARL's `MultiAgentEnv` interface over one task of `envs`: pure JAX, jit/vmap-able.

    env = envs.adapters.jaxmarl("protoss_5_vs_5")
    obs, state = env.reset(key)                              # obs: {agent: [obs_size]} + world_state
    avail = env.get_avail_actions(state)                     # {agent: [num_actions] uint8}
    obs, state, rewards, dones, infos = env.step(key, state, actions)   # actions: {agent: ...}

Duck-typed: nothing here imports jaxmarl, and the spaces below mirror `jaxmarl.environments.spaces`
(`Discrete.n`, `Box.low/high/shape/dtype`, `sample(key)`, `contains(x)`), so JaxMARL's wrappers
(`LogWrapper`, `SMAXLogWrapper`, ...) and baselines take this env where they take theirs.

Names follow JaxMARL: combat agents are `ally_0 ... ally_{N-1}` (as in SMAX), every other task's
`agent_0 ...` (as in MABrax). As JaxMARL's envs do:
  obs        {agent: `[obs_size]` float32 (the contract's padded row with agent id)} and
             `obs['world_state']` `[state_size]` (the contract's `global_state`), which MAPPO's
             world-state wrappers read, as they read SMAX's; after a step that ends an episode the
             observation is the next episode's first (the env auto-resets).
  rewards    {agent: the team reward `[]`}; dones {agent: done, '__all__': done}.
  infos      the env's `metrics`, each broadcast to `[num_agents]` (the shape JaxMARL's
             baselines reshape infos to).
  actions    discrete: {agent: int `[]` or `[1]`}; continuous: {agent: `[action_sizes[i]]`},
             or longer (extra entries ignored).
The `key` given to `step` drives the auto-reset (the contract's reset key, `state.key`, is replaced
by it), as JaxMARL's `MultiAgentEnv.step` resets with a key split from its argument. Also:
`state_size`, `num_allies` (= num_agents; SMAX's name, read by MAPPO's SMAX world-state wrapper),
`world_state(state)`, `get_obs(state)`, `agent_classes`.
"""
from __future__ import annotations

import math
from typing import Dict, Optional, Sequence

import jax
import jax.numpy as jnp

import envs
from envs.core import EnvState, action_range



class Discrete:
    """`{0, ..., n-1}`, like `jaxmarl.environments.spaces.Discrete`."""

    def __init__(self, n: int, dtype=jnp.int32):
        self.n, self.shape, self.dtype = int(n), (), dtype

    def sample(self, key: jax.Array) -> jax.Array:
        return jax.random.randint(key, self.shape, 0, self.n).astype(self.dtype)

    def contains(self, x: jax.Array) -> jax.Array:
        return jnp.logical_and(x >= 0, x < self.n)


class Box:
    """A box `[low, high]^shape`, like `jaxmarl.environments.spaces.Box`."""

    def __init__(self, low: float, high: float, shape: Sequence[int], dtype=jnp.float32):
        self.low, self.high, self.shape, self.dtype = low, high, tuple(shape), dtype

    def sample(self, key: jax.Array) -> jax.Array:
        """Uniform in the box; an unbounded box samples a standard normal."""
        if math.isfinite(self.low) and math.isfinite(self.high):
            return jax.random.uniform(key, self.shape, self.dtype, self.low, self.high)
        return jax.random.normal(key, self.shape, self.dtype)

    def contains(self, x: jax.Array) -> jax.Array:
        return jnp.logical_and(jnp.all(x >= self.low), jnp.all(x <= self.high))


def make(name: str, **overrides) -> "JaxMARLEnv":
    """A `JaxMARLEnv` over `envs.make(name, **overrides)`; combat agents are named `ally_i`."""
    prefix = "ally" if envs.family_of(name) == "envs.combat" else "agent"
    return JaxMARLEnv(envs.make(name, **overrides), agent_prefix=prefix)


class JaxMARLEnv:
    """JaxMARL's multi-agent interface over an `envs.core.Env`; see the module docstring."""

    def __init__(self, env, agent_prefix: str = "agent"):
        self.env = env
        self.num_agents = env.num_agents
        self.num_allies = env.num_agents
        self.agents = [f"{agent_prefix}_{i}" for i in range(env.num_agents)]
        self.state_size = env.state_size
        self.observation_spaces = {a: Box(-math.inf, math.inf, (env.obs_size,))
                                   for a in self.agents}
        if env.discrete:
            self.action_spaces = {a: Discrete(env.num_actions) for a in self.agents}
        else:
            self.action_spaces = {a: Box(*action_range(env, i), (size,))
                                  for i, (a, size) in enumerate(zip(self.agents, env.action_sizes))}

    def __repr__(self):
        return f"JaxMARLEnv({self.env.name!r}, agents={self.num_agents})"

    @property
    def name(self) -> str:
        return self.env.name

    @property
    def agent_classes(self) -> Dict[str, list]:
        """Every agent in one class (the tasks are cooperative, with shared policies)."""
        return {self.agents[0].rsplit("_", 1)[0]: list(self.agents)}

    def observation_space(self, agent: str):
        return self.observation_spaces[agent]

    def action_space(self, agent: str):
        return self.action_spaces[agent]

    # ------------------------------------------------------------------ state -> dicts
    def get_obs(self, state: EnvState) -> Dict[str, jax.Array]:
        """{agent: `[obs_size]`, 'world_state': `[state_size]`}."""
        obs = {a: state.obs[i] for i, a in enumerate(self.agents)}
        obs["world_state"] = state.global_state
        return obs

    def world_state(self, state: EnvState) -> jax.Array:
        """`[state_size]` the centralised critic's input."""
        return state.global_state

    def get_avail_actions(self, state: EnvState) -> Dict[str, jax.Array]:
        """{agent: `[num_actions]` uint8, 1 = available} (all ones for continuous tasks)."""
        avail = state.avail_actions.astype(jnp.uint8)
        return {a: avail[i] for i, a in enumerate(self.agents)}

    def _joint_action(self, actions: Dict[str, jax.Array]) -> jax.Array:
        """Agent dict -> the contract's `[N]` int32 or `[N, action_size]` float32 array."""
        if self.env.discrete:
            return jnp.stack([jnp.reshape(actions[a], ()) for a in self.agents]).astype(jnp.int32)
        width = self.env.action_size
        rows = [jnp.reshape(actions[a], (-1,))[:size].astype(jnp.float32)
                for a, size in zip(self.agents, self.env.action_sizes)]
        return jnp.stack([jnp.pad(r, (0, width - r.shape[0])) for r in rows])

    # ------------------------------------------------------------------ API
    def reset(self, key: jax.Array):
        """(obs dict, state) of a new episode drawn from `key`."""
        state = self.env.reset(key)
        return self.get_obs(state), state

    def step(self, key: jax.Array, state: EnvState, actions: Dict[str, jax.Array],
             reset_state: Optional[EnvState] = None):
        """(obs, state, rewards, dones, infos); auto-resets (to `reset_state` when given)."""
        nxt = self.env.step(state.replace(key=key), self._joint_action(actions))
        if reset_state is not None:
            done = nxt.done
            pick = lambda a, b: jax.tree_util.tree_map(lambda x, y: jnp.where(done, x, y), a, b)
            nxt = nxt.replace(obs=pick(reset_state.obs, nxt.obs),
                              global_state=pick(reset_state.global_state, nxt.global_state),
                              avail_actions=pick(reset_state.avail_actions, nxt.avail_actions),
                              internal=pick(reset_state.internal, nxt.internal))
        done = nxt.done
        rewards = {a: nxt.reward for a in self.agents}
        dones = {a: done for a in self.agents}
        dones["__all__"] = done
        infos = {k: jnp.full((self.num_agents,), v) for k, v in nxt.metrics.items()}
        return self.get_obs(nxt), nxt, rewards, dones, infos
