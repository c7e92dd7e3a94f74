"""Networks (Flax Linen): decentralised actors, centralised critic, local q_i / v_i and the mixer.

Agents are an array axis. With `shared=True` (default) one set of weights serves every agent
(the observation rows already carry a one-hot agent id); with `shared=False` each agent has its
own weights (`nn.vmap` over the agent axis).

- `GaussianActor`: MLP -> mean `[N, A]`, state-independent log-std `[N, A]` (MaMuJoCo).
- `CategoricalActor`: MLP -> logits `[N, K]`, unavailable actions masked (combat grid).
- `RecurrentGaussianActor`, `RecurrentCategoricalActor` (`ACTOR=gru`, the paper's SMACv2 agent):
  each observation row -> Dense(width) + tanh -> `GRUCell(GRU_HIDDEN=128)` over the episode's
  observation history -> two fully-connected layers (Dense(width) + tanh, then the output layer)
  -> Gaussian mean / masked logits. The hidden state is `[N, H]` per env (one row per agent).
- `Critic`: MLP on the global state -> `[]` (normalised value when value normalisation is on).
- `LocalQ`: `q_i(o_i, a_i)` -> `[N]`; `LocalV`: `v_i(o_i)` -> `[N]`.
- `LinearMixer`: `M_w[x] = sum_i w_i x_i + w` with `w_i = softplus(u_i) + eps > 0`, shared by
  Q_tot and V_tot; the IMAP default, under which `R = sum_i w_i r_i + (1 - gamma) w` exactly.
- `HyperMixer`: `w_i(s) = softplus(MLP(s)) + eps`, `w(s) = MLP(s)` (the authors' O-MAPL mixer).
  State-dependent weights BREAK the decomposition of R into local rewards: `Q_tot(s,a) - gamma
  V_tot(s')` mixes q at `s` and v at `s'` with different weights, so `sum_i w_i r_i + const` is
  no longer R and Proposition 4.2 holds only approximately.

The actors' distributions are distrax's (`gaussian`, `categorical`): a diagonal `Normal` over the
padded `[N, A]` action vector whose log-density and entropy are summed over each agent's own
entries, and a `Categorical` over the masked logits.

Settings: `NetworkSettings` (ACTOR, HIDDEN, GRU_HIDDEN, RNN_CHUNK, LOG_STD_INIT); `make_policy`
builds the actors of a run from them (the trainer's, and a saved run's, `imap_jax.policy`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Sequence, Tuple

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from imap_jax.keys import Section, need

MASKED_LOGIT = -1e9
ACTORS = ("mlp", "gru")


@dataclass(frozen=True)
class NetworkSettings(Section):
    """The actors' and the critic's keys. `hidden` left at None takes the env family's default
    (the Config fills it: MaMuJoCo 2x256, the combat grid 128)."""

    actor: str = "mlp"
    hidden: Optional[int] = None
    gru_hidden: int = 128  # ACTOR=gru: the GRU's hidden-state width (the paper's 128)
    rnn_chunk: int = 0     # ACTOR=gru: PPO replays chunks of this many steps from the rollout's stored hidden states (MAPPO's data_chunk_length); 0 = whole rollouts per env
    log_std_init: float = -0.5

    def check(self) -> None:
        need(self.actor in ACTORS, f"ACTOR={self.actor} is unknown; choose mlp or gru.")
        for key in ("hidden", "gru_hidden"):
            need(getattr(self, key) >= 1, f"{key.upper()}={getattr(self, key)} must be at least 1.")
        need(self.rnn_chunk >= 0, f"RNN_CHUNK={self.rnn_chunk} must be >= 0 (0 = replay whole rollouts).")
        need(self.rnn_chunk == 0 or self.actor == "gru",
             f"RNN_CHUNK={self.rnn_chunk} sets the recurrent actor's replay chunks; it needs ACTOR=gru.")


def _orth(scale: float):
    return nn.initializers.orthogonal(scale)


class MLP(nn.Module):
    """`[..., in] -> [..., out]`: tanh hidden layers, orthogonal init (sqrt 2 hidden, `out_scale` last);
    `input_norm`: a LayerNorm on the input features first (MAPPO's feature normalisation)."""

    hidden: Sequence[int]
    out: int
    out_scale: float = 1.0
    activation: Callable = nn.tanh
    input_norm: bool = False

    @nn.compact
    def __call__(self, x):
        if self.input_norm:
            x = nn.LayerNorm()(x)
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
    input_norm: bool = False

    @nn.compact
    def __call__(self, x):
        if self.shared:
            return MLP(self.hidden, self.out, self.out_scale, self.activation, self.input_norm)(x)
        per_agent = nn.vmap(
            MLP, variable_axes={"params": 0}, split_rngs={"params": True}, in_axes=0, out_axes=0
        )
        return per_agent(self.hidden, self.out, self.out_scale, self.activation, self.input_norm)(x)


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


class RecurrentTorso(nn.Module):
    """`carry [..., H], x [..., in] -> (carry [..., H], out [..., out])`: Dense(hidden[0]) + tanh,
    GRUCell(H), then the remaining hidden layers (tanh) and the output layer."""

    hidden: Sequence[int]
    gru_hidden: int
    out: int
    out_scale: float = 1.0

    @nn.compact
    def __call__(self, carry, x):
        x = nn.tanh(nn.Dense(self.hidden[0], kernel_init=_orth(np.sqrt(2.0)))(x))
        carry, y = nn.GRUCell(self.gru_hidden)(carry, x)
        return carry, MLP(tuple(self.hidden[1:]), self.out, self.out_scale)(y)


class AgentRecurrent(nn.Module):
    """`carry [N, H], x [N, in] -> (carry [N, H], out [N, out])`; shared weights or one set per agent."""

    hidden: Sequence[int]
    gru_hidden: int
    out: int
    out_scale: float = 1.0
    shared: bool = True

    @nn.compact
    def __call__(self, carry, x):
        if self.shared:
            return RecurrentTorso(self.hidden, self.gru_hidden, self.out, self.out_scale)(carry, x)
        per_agent = nn.vmap(
            RecurrentTorso, variable_axes={"params": 0}, split_rngs={"params": True},
            in_axes=(0, 0), out_axes=0,
        )
        return per_agent(self.hidden, self.gru_hidden, self.out, self.out_scale)(carry, x)


class RecurrentGaussianActor(nn.Module):
    """Continuous GRU actor. `carry [N, H], obs [N, O] -> (carry, (mean [N, A], log_std [N, A]))`."""

    num_agents: int
    action_size: int
    hidden: Sequence[int]
    gru_hidden: int
    shared: bool = True
    log_std_init: float = -0.5

    @nn.compact
    def __call__(self, carry, obs):
        torso = AgentRecurrent(self.hidden, self.gru_hidden, self.action_size, 0.01, self.shared)
        carry, mean = torso(carry, obs)
        log_std = self.param(
            "log_std", nn.initializers.constant(self.log_std_init), (self.num_agents, self.action_size)
        )
        return carry, (mean, jnp.broadcast_to(log_std, mean.shape))


class RecurrentCategoricalActor(nn.Module):
    """Discrete GRU actor. `carry [N, H], obs [N, O], avail [N, K] -> (carry, masked logits [N, K])`."""

    num_actions: int
    hidden: Sequence[int]
    gru_hidden: int
    shared: bool = True

    @nn.compact
    def __call__(self, carry, obs, avail):
        torso = AgentRecurrent(self.hidden, self.gru_hidden, self.num_actions, 0.01, self.shared)
        carry, logits = torso(carry, obs)
        return carry, jnp.where(avail, logits, MASKED_LOGIT)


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
    out_scale: float = 1.0
    input_norm: bool = False

    @nn.compact
    def __call__(self, obs, action_in):
        if self.discrete:
            q_all = AgentMLP(self.hidden, self.num_actions, self.out_scale, self.shared, nn.relu,
                             self.input_norm)(obs)
            return jnp.sum(q_all * action_in, axis=-1)
        x = jnp.concatenate([obs, action_in], axis=-1)
        return AgentMLP(self.hidden, 1, self.out_scale, self.shared, nn.relu, self.input_norm)(x)[..., 0]


class LocalV(nn.Module):
    """`v_i(o_i)`. `obs [N, O] -> [N]`."""

    hidden: Sequence[int]
    shared: bool = True
    out_scale: float = 1.0
    input_norm: bool = False

    @nn.compact
    def __call__(self, obs):
        return AgentMLP(self.hidden, 1, self.out_scale, self.shared, nn.relu, self.input_norm)(obs)[..., 0]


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

def gaussian(mean, log_std) -> distrax.Normal:
    """The diagonal Gaussian of every agent's padded action vector: batch shape `[N, A]`."""
    return distrax.Normal(mean, jnp.exp(log_std))


def categorical(logits) -> distrax.Categorical:
    """Every agent's categorical over its (masked) logits `[N, K]`: batch shape `[N]`."""
    return distrax.Categorical(logits=logits)


def gaussian_log_prob(mean, log_std, action, action_mask):
    """Per-agent log-density over the agent's own action entries. `[N, A]` x3, mask `[N, A]` -> `[N]`."""
    per_dim = gaussian(mean, log_std).log_prob(action)
    return jnp.sum(jnp.where(action_mask, per_dim, 0.0), axis=-1)


def gaussian_entropy(log_std, action_mask):
    """Per-agent entropy of the diagonal Gaussian over its own entries. `[N, A]` -> `[N]`."""
    per_dim = gaussian(jnp.zeros_like(log_std), log_std).entropy()
    return jnp.sum(jnp.where(action_mask, per_dim, 0.0), axis=-1)


def categorical_log_prob(logits, action):
    """`logits [N, K], action [N] int -> [N]`."""
    return categorical(logits).log_prob(action)


def categorical_entropy(logits):
    """`logits [N, K] -> [N]` (masked actions carry ~0 probability)."""
    return categorical(logits).entropy()


def action_mask_for(action_sizes: Sequence[int], action_size: int) -> np.ndarray:
    """`[N, A]` bool: agent i owns its first `action_sizes[i]` entries."""
    return np.arange(action_size)[None, :] < np.asarray(action_sizes)[:, None]


# -- the policy used by rollout and PPO --------------------------------------------------------

class Policy:
    """Decentralised policy of every agent: init, sample, log-prob and entropy.

    Continuous actions are `[N, A]` float (padded entries masked out of densities); discrete
    actions are `[N]` int32 (unavailable actions masked).

    Feed-forward (`gru_hidden=None`, ACTOR=mlp): `sample` / `log_prob_entropy` see one
    observation. Recurrent (`gru_hidden=H`, ACTOR=gru): the `*_step` variants take and return the
    hidden state `carry [N, H]` of one env and a flag `first []` (this step is an episode's first),
    on which the carry is reset to zeros before the step, so a new episode starts from a zero
    hidden state. The `*_step` variants also serve the MLP policy (`carry = ()`, `first` unused),
    so callers can be written once; for it they trace exactly the feed-forward computation.
    """

    def __init__(self, env, hidden: Sequence[int], shared: bool, log_std_init: float,
                 gru_hidden: Optional[int] = None):
        self.discrete = env.discrete
        self.obs_size = env.obs_size
        self.num_agents = env.num_agents
        self.recurrent = gru_hidden is not None
        self.gru_hidden = gru_hidden
        hidden = tuple(hidden)
        if env.discrete:
            self.avail_width = env.num_actions
            self.module = (RecurrentCategoricalActor(env.num_actions, hidden, gru_hidden, shared)
                           if self.recurrent else CategoricalActor(env.num_actions, hidden, shared))
        else:
            self.avail_width = env.action_size
            self.action_mask = jnp.asarray(action_mask_for(env.action_sizes, env.action_size))
            self.module = (
                RecurrentGaussianActor(env.num_agents, env.action_size, hidden, gru_hidden, shared,
                                       log_std_init)
                if self.recurrent else
                GaussianActor(env.num_agents, env.action_size, hidden, shared, log_std_init))

    def initial_carry(self, num_envs: int):
        """Zero hidden state of `num_envs` envs: `[E, N, H]`; `()` for the MLP policy."""
        if not self.recurrent:
            return ()
        return jnp.zeros((num_envs, self.num_agents, self.gru_hidden))

    def init(self, key):
        obs = jnp.zeros((self.num_agents, self.obs_size))
        args = (obs, jnp.ones((self.num_agents, self.avail_width), bool)) if self.discrete else (obs,)
        if self.recurrent:
            args = (jnp.zeros((self.num_agents, self.gru_hidden)),) + args
        return self.module.init(key, *args)

    def _dist(self, params, obs, avail):
        if self.recurrent:
            raise TypeError("this policy is recurrent (ACTOR=gru): call sample_step / "
                            "log_prob_entropy_step / mode_step with its hidden state.")
        if self.discrete:
            return self.module.apply(params, obs, avail)
        return self.module.apply(params, obs)

    def _dist_step(self, params, carry, obs, avail, first):
        """`-> (carry, distribution parameters)`; the carry is zeroed where `first`."""
        if not self.recurrent:
            return carry, self._dist(params, obs, avail)
        carry = jnp.where(first, jnp.zeros_like(carry), carry)
        if self.discrete:
            return self.module.apply(params, carry, obs, avail)
        return self.module.apply(params, carry, obs)

    def _sample_from(self, dist, key):
        if self.discrete:
            action = categorical(dist).sample(seed=key)
            return action, categorical_log_prob(dist, action)
        mean, log_std = dist
        action = gaussian(mean, log_std).sample(seed=key)
        return action, gaussian_log_prob(mean, log_std, action, self.action_mask)

    def _log_prob_entropy_of(self, dist, action):
        if self.discrete:
            return categorical_log_prob(dist, action), categorical_entropy(dist)
        mean, log_std = dist
        return (gaussian_log_prob(mean, log_std, action, self.action_mask),
                gaussian_entropy(log_std, self.action_mask))

    def _mode_of(self, dist, avail):
        if self.discrete:
            return jnp.argmax(jnp.where(avail, dist, -jnp.inf), axis=-1).astype(jnp.int32)
        return dist[0]

    # -- feed-forward -----------------------------------------------------------------------
    def sample(self, params, obs, avail, key):
        """One env's agents: `obs [N, O], avail [N, K] -> (action, log_prob [N])`."""
        return self._sample_from(self._dist(params, obs, avail), key)

    def log_prob_entropy(self, params, obs, avail, action):
        """One env's agents: `-> (log_prob [N], entropy [N])`."""
        return self._log_prob_entropy_of(self._dist(params, obs, avail), action)

    def gaussian_params(self, params, obs):
        """Feed-forward continuous policy, one env: `obs [N, O] -> (mean [N, A], log_std [N, A])`."""
        if self.discrete:
            raise TypeError("gaussian_params needs a continuous policy.")
        return self._dist(params, obs, None)

    # -- with the hidden state (any policy) ---------------------------------------------------
    def sample_step(self, params, carry, obs, avail, first, key):
        """One env: `carry [N, H] | (), obs [N, O], avail [N, K], first []
        -> (carry, action, log_prob [N])`."""
        carry, dist = self._dist_step(params, carry, obs, avail, first)
        action, log_prob = self._sample_from(dist, key)
        return carry, action, log_prob

    def log_prob_entropy_step(self, params, carry, obs, avail, first, action):
        """One env: `-> (carry, log_prob [N], entropy [N])`."""
        carry, dist = self._dist_step(params, carry, obs, avail, first)
        log_prob, entropy = self._log_prob_entropy_of(dist, action)
        return carry, log_prob, entropy

    def mode_step(self, params, carry, obs, avail, first):
        """One env: `-> (carry, deterministic action)`: the Gaussian mean (unclipped) or the
        argmax over available actions."""
        carry, dist = self._dist_step(params, carry, obs, avail, first)
        return carry, self._mode_of(dist, avail)


def sequence_log_prob_entropy(policy: Policy, params, carry0, obs, avail, action, first):
    """Replay `T` steps of `E` envs from their stored initial hidden state, resetting it at
    episode starts. `carry0 [E, N, H]`, `obs [T, E, N, O]`, `avail [T, E, N, K]`,
    `action [T, E, N(, A)]`, `first [T, E]` -> `(log_prob [T, E, N], entropy [T, E, N])`."""
    step = jax.vmap(policy.log_prob_entropy_step, in_axes=(None, 0, 0, 0, 0, 0))

    def body(carry, xs):
        o, av, f, a = xs
        carry, log_prob, entropy = step(params, carry, o, av, f, a)
        return carry, (log_prob, entropy)

    _, (log_prob, entropy) = jax.lax.scan(body, carry0, (obs, avail, first, action))
    return log_prob, entropy


def make_policy(env, settings: NetworkSettings, shared: bool) -> Policy:
    """The actors of a run on `env`: HIDDEN x 2 layers, the GRU of ACTOR=gru, agents' weights
    shared with `shared` (SHARE_PARAMS)."""
    gru_hidden = settings.gru_hidden if settings.actor == "gru" else None
    return Policy(env, (settings.hidden, settings.hidden), shared, settings.log_std_init, gru_hidden)
