"""Networks (Flax Linen): decentralised actors, centralised critic, local q_i / v_i and the mixer.

Agents are an array axis. With `shared=True` (default) one set of weights serves every agent
(the observation rows already carry a one-hot agent id); with `shared=False` each agent has its
own weights (`nn.vmap` over the agent axis).

- `GaussianActor`: MLP -> mean `[N, A]`, state-independent log-std `[N, A]` (MaMuJoCo).
- `CategoricalActor`: MLP -> logits `[N, K]`, unavailable actions masked (combat grid). A GRU(128)
  actor as in the paper is not implemented yet; this feed-forward actor is the default.
- `Critic`: MLP on the global state -> `[]` (normalised value when value normalisation is on).
- `LocalQ`: `q_i(o_i, a_i)` -> `[N]`; `LocalV`: `v_i(o_i)` -> `[N]`.
- `LinearMixer`: `M_w[x] = sum_i w_i x_i + w` with `w_i = softplus(u_i) + eps > 0`, shared by
  Q_tot and V_tot; the IMAP default, under which `R = sum_i w_i r_i + (1 - gamma) w` exactly.
- `HyperMixer`: `w_i(s) = softplus(MLP(s)) + eps`, `w(s) = MLP(s)` (the authors' O-MAPL mixer).
  State-dependent weights BREAK the decomposition of R into local rewards: `Q_tot(s,a) - gamma
  V_tot(s')` mixes q at `s` and v at `s'` with different weights, so `sum_i w_i r_i + const` is
  no longer R and Proposition 4.2 holds only approximately.
"""
from __future__ import annotations

from typing import Callable, Sequence, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

MASKED_LOGIT = -1e9
LOG_2PI = float(np.log(2.0 * np.pi))


def _orth(scale: float):
    return nn.initializers.orthogonal(scale)


class MLP(nn.Module):
    """`[..., in] -> [..., out]`: tanh hidden layers, orthogonal init (sqrt 2 hidden, `out_scale` last)."""

    hidden: Sequence[int]
    out: int
    out_scale: float = 1.0
    activation: Callable = nn.tanh

    @nn.compact
    def __call__(self, x):
        for width in self.hidden:
            x = self.activation(nn.Dense(width, kernel_init=_orth(np.sqrt(2.0)))(x))
        return nn.Dense(self.out, kernel_init=_orth(self.out_scale))(x)


class AgentMLP(nn.Module):
    """`[N, in] -> [N, out]`; one MLP for all rows (`shared`) or one per agent row."""

    hidden: Sequence[int]
    out: int
    out_scale: float = 1.0
    shared: bool = True
    activation: Callable = nn.tanh

    @nn.compact
    def __call__(self, x):
        if self.shared:
            return MLP(self.hidden, self.out, self.out_scale, self.activation)(x)
        per_agent = nn.vmap(
            MLP, variable_axes={"params": 0}, split_rngs={"params": True}, in_axes=0, out_axes=0
        )
        return per_agent(self.hidden, self.out, self.out_scale, self.activation)(x)


class GaussianActor(nn.Module):
    """Continuous actor. `obs [N, O] -> (mean [N, A], log_std [N, A])`."""

    num_agents: int
    action_size: int
    hidden: Sequence[int]
    shared: bool = True
    log_std_init: float = -0.5

    @nn.compact
    def __call__(self, obs):
        mean = AgentMLP(self.hidden, self.action_size, 0.01, self.shared)(obs)
        log_std = self.param(
            "log_std", nn.initializers.constant(self.log_std_init), (self.num_agents, self.action_size)
        )
        return mean, jnp.broadcast_to(log_std, mean.shape)


class CategoricalActor(nn.Module):
    """Discrete actor. `obs [N, O], avail [N, K] -> masked logits [N, K]`."""

    num_actions: int
    hidden: Sequence[int]
    shared: bool = True

    @nn.compact
    def __call__(self, obs, avail):
        logits = AgentMLP(self.hidden, self.num_actions, 0.01, self.shared)(obs)
        return jnp.where(avail, logits, MASKED_LOGIT)


class Critic(nn.Module):
    """Centralised critic. `global_state [S] -> []`."""

    hidden: Sequence[int]

    @nn.compact
    def __call__(self, global_state):
        return MLP(self.hidden, 1, 1.0)(global_state)[..., 0]


class LocalQ(nn.Module):
    """`q_i(o_i, a_i)`. `obs [N, O], action features [N, A'] -> [N]`.

    Continuous: the action rows are the (padded) actions. Discrete: pass one-hot actions and the
    network outputs one value per action, of which the taken one is read.
    """

    hidden: Sequence[int]
    num_actions: int
    discrete: bool
    shared: bool = True

    @nn.compact
    def __call__(self, obs, action_in):
        if self.discrete:
            q_all = AgentMLP(self.hidden, self.num_actions, 1.0, self.shared, nn.relu)(obs)
            return jnp.sum(q_all * action_in, axis=-1)
        x = jnp.concatenate([obs, action_in], axis=-1)
        return AgentMLP(self.hidden, 1, 1.0, self.shared, nn.relu)(x)[..., 0]


class LocalV(nn.Module):
    """`v_i(o_i)`. `obs [N, O] -> [N]`."""

    hidden: Sequence[int]
    shared: bool = True

    @nn.compact
    def __call__(self, obs):
        return AgentMLP(self.hidden, 1, 1.0, self.shared, nn.relu)(obs)[..., 0]


def _softplus_inverse(y: float) -> float:
    return float(np.log(np.expm1(y)))


class LinearMixer(nn.Module):
    """`global_state [S] (unused) -> (w [N] > 0, bias [])`; initial w_i = 1, bias 0."""

    num_agents: int
    eps: float = 0.01

    @nn.compact
    def __call__(self, global_state):
        del global_state
        init = _softplus_inverse(1.0 - self.eps)
        u = self.param("u", nn.initializers.constant(init), (self.num_agents,))
        bias = self.param("bias", nn.initializers.zeros, ())
        return jax.nn.softplus(u) + self.eps, bias


class HyperMixer(nn.Module):
    """State-dependent mixer (breaks Prop. 4.2's exactness): `global_state [S] -> (w [N], bias [])`."""

    num_agents: int
    hidden: int = 64
    eps: float = 0.01

    @nn.compact
    def __call__(self, global_state):
        h = nn.relu(nn.Dense(self.hidden, kernel_init=_orth(np.sqrt(2.0)))(global_state))
        u = nn.Dense(self.num_agents, kernel_init=_orth(0.01),
                     bias_init=nn.initializers.constant(_softplus_inverse(1.0 - self.eps)))(h)
        bias = MLP((self.hidden,), 1, 0.01, nn.relu)(global_state)[..., 0]
        return jax.nn.softplus(u) + self.eps, bias


def mix(weights: Tuple[jax.Array, jax.Array], values: jax.Array) -> jax.Array:
    """`M_w[x] = sum_i w_i x_i + w`. weights `([..., N], [...])`, values `[..., N]` -> `[...]`."""
    w, bias = weights
    return jnp.sum(w * values, axis=-1) + bias


# -- action distributions ---------------------------------------------------------------------

def gaussian_log_prob(mean, log_std, action, action_mask):
    """Per-agent log-density over the agent's own action entries. `[N, A]` x3, mask `[N, A]` -> `[N]`."""
    z = (action - mean) * jnp.exp(-log_std)
    per_dim = -0.5 * (z * z + LOG_2PI) - log_std
    return jnp.sum(jnp.where(action_mask, per_dim, 0.0), axis=-1)


def gaussian_entropy(log_std, action_mask):
    """Per-agent entropy of the diagonal Gaussian over its own entries. `[N, A]` -> `[N]`."""
    per_dim = 0.5 * (1.0 + LOG_2PI) + log_std
    return jnp.sum(jnp.where(action_mask, per_dim, 0.0), axis=-1)


def categorical_log_prob(logits, action):
    """`logits [N, K], action [N] int -> [N]`."""
    logp = jax.nn.log_softmax(logits, axis=-1)
    return jnp.take_along_axis(logp, action[:, None], axis=-1)[:, 0]


def categorical_entropy(logits):
    """`logits [N, K] -> [N]` (masked actions carry ~0 probability)."""
    logp = jax.nn.log_softmax(logits, axis=-1)
    return -jnp.sum(jnp.exp(logp) * logp, axis=-1)


def action_mask_for(action_sizes: Sequence[int], action_size: int) -> np.ndarray:
    """`[N, A]` bool: agent i owns its first `action_sizes[i]` entries."""
    return np.arange(action_size)[None, :] < np.asarray(action_sizes)[:, None]


# -- the policy used by rollout and PPO --------------------------------------------------------

class Policy:
    """Decentralised policy of every agent: init, sample, log-prob and entropy.

    Continuous actions are `[N, A]` float (padded entries masked out of densities); discrete
    actions are `[N]` int32 (unavailable actions masked).
    """

    def __init__(self, env, hidden: Sequence[int], shared: bool, log_std_init: float):
        self.discrete = env.discrete
        self.obs_size = env.obs_size
        self.num_agents = env.num_agents
        if env.discrete:
            self.module = CategoricalActor(env.num_actions, tuple(hidden), shared)
            self.avail_width = env.num_actions
        else:
            self.module = GaussianActor(env.num_agents, env.action_size, tuple(hidden), shared, log_std_init)
            self.avail_width = env.action_size
            self.action_mask = jnp.asarray(action_mask_for(env.action_sizes, env.action_size))

    def init(self, key):
        obs = jnp.zeros((self.num_agents, self.obs_size))
        if self.discrete:
            return self.module.init(key, obs, jnp.ones((self.num_agents, self.avail_width), bool))
        return self.module.init(key, obs)

    def _dist(self, params, obs, avail):
        if self.discrete:
            return self.module.apply(params, obs, avail)
        return self.module.apply(params, obs)

    def sample(self, params, obs, avail, key):
        """One env's agents: `obs [N, O], avail [N, K] -> (action, log_prob [N])`."""
        if self.discrete:
            logits = self._dist(params, obs, avail)
            action = jax.random.categorical(key, logits, axis=-1).astype(jnp.int32)
            return action, categorical_log_prob(logits, action)
        mean, log_std = self._dist(params, obs, avail)
        action = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
        return action, gaussian_log_prob(mean, log_std, action, self.action_mask)

    def log_prob_entropy(self, params, obs, avail, action):
        """One env's agents: `-> (log_prob [N], entropy [N])`."""
        if self.discrete:
            logits = self._dist(params, obs, avail)
            return categorical_log_prob(logits, action), categorical_entropy(logits)
        mean, log_std = self._dist(params, obs, avail)
        return (gaussian_log_prob(mean, log_std, action, self.action_mask),
                gaussian_entropy(log_std, self.action_mask))
