"""The environment contract shared by every task in `envs/`.

An environment is a plain Python object with static attributes (sizes, names) and two pure,
jit/vmap-able functions:

    state = env.reset(key)             # EnvState of one environment (no batch axis)
    state = env.step(state, actions)   # auto-resets inside when the episode ends

Agents are an array axis, never a dict: `N = env.num_agents`.

Continuous tasks (MaMuJoCo): `actions` is `[N, env.action_size]` float32; agent i uses its
first `env.action_sizes[i]` entries, the rest are ignored.
Discrete tasks (combat grid): `actions` is `[N]` int32 in `[0, env.num_actions)`, and
`state.avail_actions` `[N, num_actions]` says which are allowed.

Auto-reset: when a step ends an episode (`terminated | truncated`), the returned state already
holds the first observation of the next episode in `obs`/`global_state`, while
`final_obs`/`final_global_state` hold the observation the step actually reached (the s_{t+1}
needed to bootstrap through a truncation, or to compute `Q(s_t,a_t) - gamma V(s_{t+1})`).
When the step does not end an episode, `final_obs == obs`.

Episode bookkeeping lives in `metrics` (scalars per environment):
    episode_return   dense team return of the current episode, this step included
    episode_length   steps of the current episode, this step included
On a step with `done`, these are the finished episode's totals; the next step starts from 0.
Tasks may add their own metrics (e.g. `won`, `nan_reset`).

`features` `[env.num_features]` are interpretable per-episode features (for preference judges),
valid at the step that ends an episode; `env.feature_names` names each entry.

Options: each family lists the keyword overrides `envs.make(name, **options)` takes as `Option`s
(`OPTIONS` in its module); `envs.check_options` runs `check_overrides` on them before anything is
built, and an `OptionError` names the option and what it must be.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Any, Callable, Dict, Optional, Protocol, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


# the policies' continuous action range: actions are clipped to [-1, 1] before env.step. Every
# MaMuJoCo actuator takes [-1, 1] but the Humanoids' ([-0.4, 0.4]), which their env clips to.
ACTION_BOUND = 1.0


@struct.dataclass
class EnvState:
    """State of one environment. Shapes are for a single env; vmap adds a leading batch axis.

    Attributes:
      obs: `[N, obs_size]` per-agent observations (padded, with agent id; see the task docs).
      global_state: `[state_size]` centralised state for the critic.
      reward: `[]` team reward of the step that produced this state (dense or sparse, per the
        env's `reward` option).
      terminated: `[]` bool, the episode ended in a terminal state (no bootstrapping).
      truncated: `[]` bool, the episode hit its time limit (bootstrap from `final_obs`).
      final_obs: `[N, obs_size]` observation reached by this step, before any auto-reset.
      final_global_state: `[state_size]` likewise for the global state.
      avail_actions: `[N, num_actions]` bool for discrete tasks; `[N, action_size]` all-True for
        continuous tasks.
      features: `[num_features]` interpretable episode features (valid when done).
      metrics: dict of `[]` scalars; see the module docstring.
      internal: task-specific physics / game state (treat as opaque).
      key: PRNG key carried for resets and stochastic dynamics.
    """

    obs: jax.Array
    global_state: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    final_obs: jax.Array
    final_global_state: jax.Array
    avail_actions: jax.Array
    features: jax.Array
    metrics: Dict[str, jax.Array]
    internal: Any
    key: jax.Array

    @property
    def done(self) -> jax.Array:
        """`[]` bool: the step that produced this state ended an episode."""
        return jnp.logical_or(self.terminated, self.truncated)


class Env(Protocol):
    """What the trainer relies on. Every task in `envs/` provides these attributes."""

    name: str
    num_agents: int
    obs_size: int
    obs_sizes: Tuple[int, ...]
    state_size: int
    episode_length: int
    discrete: bool
    action_size: int          # continuous: padded width of an action row; discrete: 1
    action_sizes: Tuple[int, ...]
    num_actions: int          # discrete: number of actions; continuous: equals action_size
    num_features: int
    feature_names: Tuple[str, ...]

    def reset(self, key: jax.Array) -> EnvState: ...

    def step(self, state: EnvState, actions: jax.Array) -> EnvState: ...


def batch_rollout(env, num_envs: int, num_steps: int, act: Callable, record: Callable = lambda states: ()):
    """`run(key) -> (states [E] after the last step, records [T, ...])`, pure and jit-able:
    `num_envs` envs reset from the first of `split(key)`, then `num_steps` steps of
    `vmap(env.step)` with `act(states, key) -> actions [E, N(, A)]`, one key per step from the
    second; `record(states)` after each step is stacked. What the benchmarks and the judges'
    agreement experiment step (random actions, scripted ones) instead of the trainer's rollout."""

    def run(key):
        key_reset, key_steps = jax.random.split(key)
        states = jax.vmap(env.reset)(jax.random.split(key_reset, num_envs))

        def body(states, key_step):
            states = jax.vmap(env.step)(states, act(states, key_step))
            return states, record(states)

        return jax.lax.scan(body, states, jax.random.split(key_steps, num_steps))

    return run


def action_range(env, agent: int) -> Tuple[float, float]:
    """`(low, high)` of agent `agent`'s continuous actions: the env's control range
    (`action_low / action_high [N, A]`, MaMuJoCo) where it has one, else +-ACTION_BOUND. Raises
    ValueError if the agent's entries have different ranges (no task here has)."""
    low = getattr(env, "action_low", None)
    if low is None:
        return -ACTION_BOUND, ACTION_BOUND
    size = env.action_sizes[agent]
    lows, highs = np.unique(low[agent, :size]), np.unique(env.action_high[agent, :size])
    if len(lows) != 1 or len(highs) != 1:
        raise ValueError(f"{env.name}: agent {agent}'s action entries have different ranges")
    return float(lows[0]), float(highs[0])


def uniform_actions(env, states, key: jax.Array) -> jax.Array:
    """Random actions of a batch of states `[E]`: continuous `[E, N, A]` uniform in each
    agent's `action_range` (padding entries in [-ACTION_BOUND, ACTION_BOUND]); discrete `[E, N]`
    uniform over each agent's available actions."""
    batch = states.avail_actions.shape[0]
    if not env.discrete:
        low = np.full((env.num_agents, env.action_size), -ACTION_BOUND, np.float32)
        high = -low
        for i in range(env.num_agents):
            low[i, : env.action_sizes[i]], high[i, : env.action_sizes[i]] = action_range(env, i)
        return jax.random.uniform(key, (batch, env.num_agents, env.action_size), jnp.float32,
                                  low, high)
    logits = jnp.where(states.avail_actions, 0.0, -jnp.inf)
    return jax.random.categorical(key, logits).astype(jnp.int32)


def agent_ids(num_agents: int) -> jax.Array:
    """`[N, N]` one-hot agent ids, appended to padded observations."""
    return jnp.eye(num_agents, dtype=jnp.float32)


def pad_rows(rows: Sequence[jax.Array], width: int) -> jax.Array:
    """Stack 1-D arrays of different lengths into `[len(rows), width]`, zero padded."""
    return jnp.stack([jnp.pad(r, (0, width - r.shape[0])) for r in rows])


def update_episode_metrics(
    prev: EnvState, dense_reward: jax.Array, done: jax.Array
) -> Dict[str, jax.Array]:
    """Running episode return/length: restart from 0 after the previous step ended an episode.

    Args:
      prev: the state the step started from.
      dense_reward: `[]` dense team reward of this step.
      done: `[]` bool, this step ends the episode (unused here, kept for symmetry).
    Returns:
      dict with `episode_return`, `episode_length` (`[]` each).
    """
    del done
    restart = prev.done
    ret = jnp.where(restart, 0.0, prev.metrics["episode_return"]) + dense_reward
    length = jnp.where(restart, 0, prev.metrics["episode_length"]) + 1
    return {"episode_return": ret, "episode_length": length}


def select_tree(pred: jax.Array, on_true: Any, on_false: Any) -> Any:
    """`jnp.where(pred, a, b)` leaf by leaf over two pytrees of the same structure."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)


class UnknownNameError(ValueError):
    """Raised for an unknown task, scenario or partition name; the message lists valid ones."""


def unknown_name(kind: str, name: str, valid: Sequence[str]) -> UnknownNameError:
    return UnknownNameError(
        f"unknown {kind} {name!r}; valid {kind}s are: {', '.join(sorted(valid))}"
    )


# -- options: the keyword overrides of `envs.make(name, **options)`, checked before anything is built

class OptionError(ValueError):
    """An option of `envs.make` that the task cannot take: `key` names it, `value` is what was
    given, `problem` says what it must be; the message is `key=value problem`."""

    def __init__(self, key: str, value: Any, problem: str):
        self.key, self.value, self.problem = key, value, problem
        super().__init__(f"{key}={value!r} {problem}")


class UnknownOptionError(OptionError, TypeError):
    """An option the task does not have (a TypeError too, as an unexpected keyword argument is);
    `valid` lists the options it has."""

    def __init__(self, key: str, value: Any, task: str, valid: Sequence[str]):
        self.valid = tuple(valid)
        super().__init__(key, value, f"is not an option of {task}; its options are: {', '.join(self.valid)}")


class OptionChoiceError(OptionError, UnknownNameError):
    """A named choice (a backend, a reward mode) that is not one of `choices`."""

    def __init__(self, key: str, value: Any, choices: Sequence[str]):
        self.choices = tuple(choices)
        super().__init__(key, value, f"is unknown; choose one of {', '.join(self.choices)}")


@dataclass(frozen=True)
class Option:
    """The values one option takes: `kind` is "whole" (an integer, or an integral float such as
    1e3), "number", "flag" (a bool) or "choice" (one of `choices`); `low` / `high` bound numbers
    (inclusive); `none`: None is allowed (the task's own default)."""

    kind: str
    low: Optional[float] = None
    high: Optional[float] = None
    choices: Tuple[str, ...] = ()
    none: bool = False

    def check(self, key: str, value: Any) -> None:
        """Raise OptionError (OptionChoiceError for a choice) unless `value` is one of these values."""
        if value is None and self.none:
            return
        if self.kind == "choice":
            if not isinstance(value, str) or value not in self.choices:
                raise OptionChoiceError(key, value, self.choices)
            return
        if self.kind == "flag":
            if not isinstance(value, (bool, np.bool_)):
                raise OptionError(key, value, "must be true or false")
            return
        is_number = isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))
        whole = self.kind == "whole"
        ok = is_number and math.isfinite(value) and (not whole or float(value).is_integer())
        ok = ok and (self.low is None or value >= self.low) and (self.high is None or value <= self.high)
        if not ok:
            raise OptionError(key, value, f"must be {'a whole number' if whole else 'a number'}{self._range()}")

    def _range(self) -> str:
        if self.low is not None and self.high is not None:
            return f" in [{self.low:g}, {self.high:g}]"
        if self.low is not None:
            return f" >= {self.low:g}"
        return f" <= {self.high:g}" if self.high is not None else ""


def check_overrides(task: str, overrides: Dict[str, Any], options: Dict[str, Option]) -> None:
    """Check every override of `envs.make(task, **overrides)` against the family's `options`
    (name -> Option): an unknown name raises UnknownOptionError, a bad value OptionError."""
    for key, value in overrides.items():
        if key not in options:
            raise UnknownOptionError(key, value, task, tuple(options))
        options[key].check(key, value)
