"""A PettingZoo `ParallelEnv` over one task of `envs`: numpy in, numpy out.

    env = envs.adapters.pettingzoo("protoss_5_vs_5")
    obs, infos = env.reset(seed=0)
    while env.agents:
        actions = {a: env.action_space(a).sample(mask=infos[a]["action_mask"]) for a in env.agents}
        obs, rewards, terminations, truncations, infos = env.step(actions)
        critic_input = env.state()

Agents are `agent_0 ... agent_{N-1}`, as MaMuJoCo's PettingZoo env names them and in the index
order of SMACv2's agents; they all stay in `env.agents` until the episode ends (a dead combat
unit stays, with only no-op available, as in SMACv2), then `env.agents` is empty until `reset`.

Spaces come from the env contract (`envs/core.py`):
  observation  Box(-inf, inf, (obs_size,), float32): the contract's padded row with the one-hot
               agent id (the same for every agent); with `action_mask='observation'` a Dict
               {'observation': that Box, 'action_mask': Box(0, 1, (num_actions,), int8)}.
  action       discrete: Discrete(num_actions); continuous: Box(low, high, (action_sizes[i],),
               float32), the agent's control range (`envs.core.action_range`: [-1, 1] on
               every MaMuJoCo robot but the Humanoids, [-0.4, 0.4]).
  state        `state_space` Box(-inf, inf, (state_size,), float32); `state()` returns the
               contract's `global_state` (after a step, the state that step reached).

Rewards are the team reward of the contract (`state.reward`), given to every agent.
`terminations`/`truncations` are the contract's `terminated`/`truncated` for every agent. On the
step that ends an episode the observation and `state()` are the ones the step reached
(`final_obs`, `final_global_state`), never the auto-reset's next episode.
Infos: every agent's info holds the env's `metrics` (running `episode_return`, `episode_length`,
task metrics such as `won`) as Python numbers at every step, the same keys each time, and for
discrete tasks with `action_mask='info'` its `action_mask` (int8, 1 = available).

Where the mask goes: the default, infos, is read by TorchRL's PettingZoo wrapper (and so
BenchMARL) and keeps the observation a flat Box, which EPyMARL's PettingZoo path needs (it
flattens and pads observations into the policy input and ignores masks either way).
`action_mask='observation'` follows PettingZoo's own convention (its test utilities and RLlib read
the mask there). Actions outside a mask are executed as the env contract executes them (as
JaxMARL's SMAX does; SMACv2 asserts instead).

Seeding: `reset(seed=s)` starts a new key `PRNGKey(s)`; `reset()` without a seed continues from
the last key (a fresh random one the first time). Rendering: `render_mode` must be None.

Compiling: `env.reset`/`env.step` are jitted once per (task, overrides, compiler options) and
shared by every adapter built with `make` (the functions are pure, so sharing is safe);
`PettingZooEnv(env)` on an env object jits its own.
"""
from __future__ import annotations

import functools
from typing import Any, Callable, Dict, Mapping, Optional, Tuple

import gymnasium
import jax
import numpy as np
from pettingzoo import ParallelEnv

import envs
from envs.core import action_range

MASK_PLACES = ("info", "observation")


def _outputs(state, reached: bool) -> Dict[str, Any]:
    """The parts of an `EnvState` the host needs, as one small pytree (one device-to-host copy)."""
    return {
        "obs": state.final_obs if reached else state.obs,
        "global_state": state.final_global_state if reached else state.global_state,
        "avail_actions": state.avail_actions,
        "reward": state.reward,
        "terminated": state.terminated,
        "truncated": state.truncated,
        "metrics": state.metrics,
    }


def strong(tree):
    """`tree` with every leaf's weak type made strong, so that `step`'s output state has the same
    avals as `reset`'s and the jitted step compiles once (e.g. `jnp.where(done, 1.0, 0.0)` is
    weakly typed)."""
    def leaf(x):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.extended):  # typed PRNG keys are never weak
            return x
        return jax.lax.convert_element_type(x, x.dtype)

    return jax.tree_util.tree_map(leaf, tree)


def compile_programs(env, compiler_options: Optional[Mapping[str, Any]] = None
                     ) -> Tuple[Callable, Callable]:
    """Jitted `reset(key) -> (state, outputs)` and `step(state, actions) -> (state, outputs)`."""
    opts = dict(compiler_options) if compiler_options else None

    def reset(key):
        state = strong(env.reset(key))
        return state, _outputs(state, reached=False)

    def step(state, actions):
        state = strong(env.step(state, actions))
        return state, _outputs(state, reached=True)

    return jax.jit(reset, compiler_options=opts), jax.jit(step, compiler_options=opts)


@functools.lru_cache(maxsize=None)
def _programs(name: str, overrides: Tuple, compiler_options: Tuple):
    env = envs.make(name, **dict(overrides))
    return (env,) + compile_programs(env, dict(compiler_options))


def make(name: str, action_mask: str = "info", render_mode: Optional[str] = None,
         compiler_options: Optional[Dict[str, Any]] = None, **overrides) -> "PettingZooEnv":
    """A `PettingZooEnv` over `envs.make(name, **overrides)`, sharing compiled programs."""
    try:
        key = (name, tuple(sorted(overrides.items())),
               tuple(sorted((compiler_options or {}).items())))
        hash(key)
    except TypeError:  # unhashable override values: build and compile privately
        env = envs.make(name, **overrides)
        return PettingZooEnv(env, compile_programs(env, compiler_options), action_mask,
                             render_mode)
    env, reset, step = _programs(*key)
    return PettingZooEnv(env, (reset, step), action_mask, render_mode)


class PettingZooEnv(ParallelEnv):
    """PettingZoo's parallel API over an `envs.core.Env`; see the module docstring."""

    metadata = {"name": "imap_jax", "render_modes": [], "is_parallelizable": True}

    def __init__(self, env, programs: Optional[Tuple[Callable, Callable]] = None,
                 action_mask: str = "info", render_mode: Optional[str] = None):
        if render_mode is not None:
            raise ValueError(f"render_mode must be None (these envs have no renderer), got "
                             f"{render_mode!r}")
        if action_mask not in MASK_PLACES:
            raise ValueError(f"action_mask must be one of {MASK_PLACES}, got {action_mask!r}")
        self.env = env
        self.render_mode = None
        self._reset_fn, self._step_fn = programs or compile_programs(env)
        self._mask_in_obs = env.discrete and action_mask == "observation"
        self._mask_in_info = env.discrete and action_mask == "info"
        self.possible_agents = [f"agent_{i}" for i in range(env.num_agents)]
        self.agents = []
        self.state_size = env.state_size
        self.state_space = gymnasium.spaces.Box(-np.inf, np.inf, (env.state_size,), np.float32)
        self.observation_spaces = {a: self._observation_space() for a in self.possible_agents}
        self.action_spaces = {a: self._action_space(i) for i, a in enumerate(self.possible_agents)}
        self._key = None
        self._state = None
        self._global_state = None

    def __repr__(self):
        return f"PettingZooEnv({self.env.name!r}, agents={len(self.possible_agents)})"

    # ------------------------------------------------------------------ spaces
    def _observation_space(self) -> gymnasium.Space:
        box = gymnasium.spaces.Box(-np.inf, np.inf, (self.env.obs_size,), np.float32)
        if not self._mask_in_obs:
            return box
        mask = gymnasium.spaces.Box(0, 1, (self.env.num_actions,), np.int8)
        return gymnasium.spaces.Dict({"observation": box, "action_mask": mask})

    def _action_space(self, i: int) -> gymnasium.Space:
        if self.env.discrete:
            return gymnasium.spaces.Discrete(self.env.num_actions)
        low, high = action_range(self.env, i)
        return gymnasium.spaces.Box(low, high, (self.env.action_sizes[i],), np.float32)

    def observation_space(self, agent: str) -> gymnasium.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.Space:
        return self.action_spaces[agent]

    # ------------------------------------------------------------------ host conversion
    def _joint_action(self, actions: Mapping[str, Any]) -> np.ndarray:
        """Agent dict -> the contract's `[N]` int32 or `[N, action_size]` float32 array."""
        missing = [a for a in self.possible_agents if a not in actions]
        if missing:
            raise KeyError(f"no action for agent(s) {missing}: every agent acts at every step")
        if self.env.discrete:
            joint = np.asarray([np.asarray(actions[a]).item() for a in self.possible_agents])
            if np.any((joint < 0) | (joint >= self.env.num_actions)):
                raise ValueError(f"discrete actions must be in [0, {self.env.num_actions}), "
                                 f"got {joint.tolist()}")
            return joint.astype(np.int32)
        joint = np.zeros((self.env.num_agents, self.env.action_size), np.float32)
        for i, a in enumerate(self.possible_agents):
            row = np.asarray(actions[a], np.float32).reshape(-1)
            if row.shape != (self.env.action_sizes[i],):
                raise ValueError(f"{a}'s action must have shape ({self.env.action_sizes[i]},), "
                                 f"got {np.shape(actions[a])}")
            joint[i, :row.shape[0]] = row
        return joint

    def _host(self, out: Dict[str, Any]):
        """(observations, infos) dicts of the outputs `out` (already numpy)."""
        metrics = {k: np.asarray(v).item() for k, v in out["metrics"].items()}
        mask = out["avail_actions"].astype(np.int8)
        obs, infos = {}, {}
        for i, a in enumerate(self.possible_agents):
            row = out["obs"][i].astype(np.float32)
            obs[a] = {"observation": row, "action_mask": mask[i]} if self._mask_in_obs else row
            infos[a] = dict(metrics, action_mask=mask[i]) if self._mask_in_info else dict(metrics)
        self._global_state = out["global_state"].astype(np.float32)
        return obs, infos

    # ------------------------------------------------------------------ API
    def reset(self, seed: Optional[int] = None, options: Optional[dict] = None):
        """New episode; returns (observations, infos). `options` is accepted and unused."""
        del options
        if seed is not None:
            self._key = jax.random.PRNGKey(seed)
        elif self._key is None:
            self._key = jax.random.PRNGKey(np.random.SeedSequence().generate_state(1)[0])
        self._key, key = jax.random.split(self._key)
        self._state, out = self._reset_fn(key)
        self.agents = list(self.possible_agents)
        return self._host(jax.device_get(out))

    def step(self, actions: Mapping[str, Any]):
        """One env step; returns (observations, rewards, terminations, truncations, infos)."""
        if not self.agents:
            raise RuntimeError("the episode has ended (or never started): call reset() first")
        self._state, out = self._step_fn(self._state, self._joint_action(actions))
        out = jax.device_get(out)
        obs, infos = self._host(out)
        reward, terminated, truncated = (float(out["reward"]), bool(out["terminated"]),
                                         bool(out["truncated"]))
        agents = self.possible_agents
        rewards = dict.fromkeys(agents, reward)
        terminations = dict.fromkeys(agents, terminated)
        truncations = dict.fromkeys(agents, truncated)
        if terminated or truncated:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """`[state_size]` float32 global state for a centralised critic (see the module doc)."""
        if self._global_state is None:
            raise RuntimeError("call reset() before state()")
        return self._global_state.copy()

    def render(self) -> None:
        """No renderer (`render_mode` is always None)."""
        return None

    def close(self) -> None:
        """Nothing to release."""
