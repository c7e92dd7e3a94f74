"""PPO update: per-agent clipped surrogate on each agent's advantage stream, entropy bonus,
advantage normalisation, clipped value loss with running value normalisation, grad-norm clip,
`epochs x minibatches` scans.

Actor loss (the paper's Eq. for L_actor / L^dual_actor, minimised):

    L_pi = -mean_t sum_i [min(rho_i A_i, clip(rho_i, 1-eps, 1+eps) A_i) + ent_coef H_i]

with `A_i = A_tot` for every agent (global stream) or `A_i = A^loc_i` (local stream).
Critic loss (normalised space, MAPPO): `0.5 mean max((V - R)^2, (V_clip - R)^2)`.

Minibatches. Feed-forward actors: every epoch shuffles the `T * E` steps and splits them into
`num_minibatches` of `minibatch_size`. Recurrent actors (`policy.recurrent`, ACTOR=gru; the
PureJaxRL PPO-RNN scheme): the batch stays time-major `[T, E, ...]`; every epoch shuffles the
ENVIRONMENTS and splits them into `num_minibatches` groups of `E / num_minibatches` envs, and each
group's log-probs are recomputed by replaying its full `[T]` sequences from the hidden state the
rollout started from (`PPOBatch.carry0`), resetting it at episode starts (`PPOBatch.first`), with
gradients through the whole sequence. Before the first update this replay reproduces the
rollout's log-probs, so the first minibatch's ratio is 1. With `RNN_CHUNK=L` (`time_chunks`, the
MAPPO recurrent generator's `data_chunk_length`) each env's rollout is first cut into `T / L`
sequences of L steps, each replayed from the hidden state the rollout stored at its start (computed
by the collecting parameters, as in MAPPO), and the chunks are shuffled and grouped instead of the
envs: the same minibatch sizes with L sequential steps per replay instead of T. The losses then
see the group's `T * E / num_minibatches` steps flattened, exactly as in the feed-forward case.

Settings: `PPOSettings` (LR, CLIP_EPS, ..., ADV_NORM, VALUE_NORM, and Online-IPL's AWBC_BETA /
AWBC_NORM, its policy loss's keys), the keys this stage reads and nothing else.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Dict, NamedTuple, Optional

import chex
import jax
import jax.numpy as jnp
import optax

from imap_jax.awbc import awbc_actor_loss
from imap_jax.keys import Section, need
from imap_jax.networks import sequence_log_prob_entropy

ADV_EPS = 1e-8
VAR_EPS = 1e-5
ADV_NORM_MODES = ("joint", "per_agent", "none")


@dataclass(frozen=True)
class PPOSettings(Section):
    """PPO's keys (Appendix C). `lr` and `minibatch_size` left at None take the env family's
    default (the Config fills them: MaMuJoCo 3e-4 / 512, the combat grid 5e-4 / 256)."""

    lr: Optional[float] = None
    clip_eps: float = 0.2
    value_clip: float = 0.2
    ent_coef: float = 0.01
    value_coef: float = 1.0
    epochs: int = 10
    minibatch_size: Optional[int] = None
    max_grad_norm: float = 10.0
    adv_norm: str = "joint"     # joint (one mean/std over agents) | per_agent | none; true/false = joint/none
    value_norm: bool = True
    # Online-IPL's policy loss (imap_jax/awbc.py)
    awbc_beta: Optional[float] = None  # its AWBC weight temperature; None = BETA (the paper's one beta)
    awbc_norm: bool = False     # Q_tot - V_tot over its rollout-batch std before the temperature

    def check(self) -> None:
        for key in ("epochs", "minibatch_size"):
            need(getattr(self, key) >= 1, f"{key.upper()}={getattr(self, key)} must be at least 1.")
        for key in ("lr", "clip_eps", "max_grad_norm"):
            need(getattr(self, key) > 0, f"{key.upper()}={getattr(self, key)} must be positive.")
        for key in ("ent_coef", "value_coef", "value_clip"):
            need(getattr(self, key) >= 0, f"{key.upper()}={getattr(self, key)} must be >= 0.")
        need(self.adv_norm in ADV_NORM_MODES,
             f"ADV_NORM={self.adv_norm} is unknown; choose {', '.join(ADV_NORM_MODES)}.")
        need(self.awbc_beta is None or self.awbc_beta > 0, f"AWBC_BETA={self.awbc_beta} must be positive.")


class ValueNorm(NamedTuple):
    """Running mean / variance of value targets (all batches so far)."""

    mean: jax.Array   # []
    var: jax.Array    # []
    count: jax.Array  # []


def value_norm_init() -> ValueNorm:
    return ValueNorm(jnp.zeros(()), jnp.ones(()), jnp.zeros(()))


def value_norm_update(vn: ValueNorm, x: jax.Array) -> ValueNorm:
    """Merge the batch `x [...]` into the running statistics (parallel Welford)."""
    n = jnp.asarray(x.size, jnp.float32)
    mean_b, var_b = jnp.mean(x), jnp.var(x)
    total = vn.count + n
    delta = mean_b - vn.mean
    mean = vn.mean + delta * n / total
    m2 = vn.var * vn.count + var_b * n + delta ** 2 * vn.count * n / total
    return ValueNorm(mean, m2 / total, total)


def normalize(vn: ValueNorm, x):
    return (x - vn.mean) / jnp.sqrt(vn.var + VAR_EPS)


def denormalize(vn: ValueNorm, x):
    return x * jnp.sqrt(vn.var + VAR_EPS) + vn.mean


def normalize_advantages(adv: jax.Array) -> jax.Array:
    """Zero mean, unit std over the whole batch (every axis)."""
    return (adv - jnp.mean(adv)) / (jnp.std(adv) + ADV_EPS)


def normalize_advantages_per_agent(adv: jax.Array) -> jax.Array:
    """Zero mean, unit std per agent: statistics over every axis but the last (`[..., N]`).

    Invariant to a positive scale per agent, `A_i -> c_i A_i`: the linear mixer's freedom
    `w_i -> c_i w_i, q_i, v_i -> q_i / c_i, v_i / c_i` scales the exact local advantage A_i by
    1 / c_i, so only this normalisation makes the local streams independent of it."""
    axes = tuple(range(adv.ndim - 1))
    mean = jnp.mean(adv, axis=axes, keepdims=True)
    return (adv - mean) / (jnp.std(adv, axis=axes, keepdims=True) + ADV_EPS)


def apply_advantage_norm(adv: jax.Array, mode: str) -> jax.Array:
    """ADV_NORM: 'joint' (whole batch, agents together), 'per_agent', or 'none'. `adv [..., N]`."""
    if mode == "joint":
        return normalize_advantages(adv)
    if mode == "per_agent":
        return normalize_advantages_per_agent(adv)
    if mode == "none":
        return adv
    raise ValueError(f"advantage normalisation must be joint, per_agent or none, got {mode!r}")


class PPOBatch(NamedTuple):
    """Training samples: flattened `[B, ...]` (B = T * E) for feed-forward actors; time-major
    `[T, E, ...]` (shapes below with `B` read as `T, E`) plus `first` and `carry0` for recurrent ones."""

    obs: jax.Array           # [B, N, O]
    avail: jax.Array         # [B, N, K]
    action: jax.Array        # [B, N, A] | [B, N]
    log_prob: jax.Array      # [B, N]
    advantage: jax.Array     # [B, N] (global stream broadcast over agents)
    global_state: jax.Array  # [B, S]
    value_old: jax.Array     # [B] normalised critic output at collection
    target: jax.Array        # [B] normalised return target
    q_minus_v: jax.Array     # [B] Q_tot - V_tot (AWBC losses; zeros where unused)
    first: Any = ()          # [T, E] bool episode starts (recurrent actors only)
    carry0: Any = ()         # [E, N, H] actor hidden state at the rollout's start (recurrent only)


def clipped_surrogate(log_prob, log_prob_old, advantage, clip_eps: float):
    """Per-sample, per-agent PPO objective (to maximise). All `[..., N]`."""
    chex.assert_equal_shape([log_prob, log_prob_old, advantage])
    ratio = jnp.exp(log_prob - log_prob_old)
    clipped = jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps)
    return jnp.minimum(ratio * advantage, clipped * advantage), ratio


def ppo_actor_loss(log_prob, entropy, batch: PPOBatch, settings: PPOSettings):
    """`-mean_t sum_i (surrogate_i + ent_coef H_i)`; returns `(loss, metrics)`."""
    chex.assert_rank(log_prob, 2)
    chex.assert_equal_shape([log_prob, entropy, batch.log_prob, batch.advantage])
    surr, ratio = clipped_surrogate(log_prob, batch.log_prob, batch.advantage, settings.clip_eps)
    loss = -jnp.mean(jnp.sum(surr + settings.ent_coef * entropy, axis=-1))
    log_ratio = log_prob - batch.log_prob
    metrics = {
        "ppo/actor_loss": loss,
        "ppo/entropy": jnp.mean(entropy),
        "ppo/approx_kl": jnp.mean((ratio - 1.0) - log_ratio),
        "ppo/clip_frac": jnp.mean((jnp.abs(ratio - 1.0) > settings.clip_eps).astype(jnp.float32)),
    }
    return loss, metrics


# policy losses by name: `loss(log_prob [B, N], entropy [B, N], batch, settings) -> (loss, metrics)`.
# "awbc" (Online-IPL, `imap_jax/awbc.py`) is advantage-weighted BC on `batch.q_minus_v`; it also
# takes `beta=` (`awbc.temperature`: AWBC_BETA, else the reward model's BETA), which the
# trainer binds (`functools.partial`), so that this stage reads no key outside PPOSettings.
POLICY_LOSSES: Dict[str, Callable] = {"ppo": ppo_actor_loss, "awbc": awbc_actor_loss}
# the policy losses that read `batch.q_minus_v` (the trainer computes it only for these)
READS_Q_MINUS_V = frozenset({"awbc"})


def value_loss(value, value_old, target, clip: float):
    """Clipped value loss in normalised space. All `[B]`."""
    chex.assert_rank(value, 1)
    chex.assert_equal_shape([value, value_old, target])
    value_clipped = value_old + jnp.clip(value - value_old, -clip, clip)
    return 0.5 * jnp.mean(jnp.maximum((value - target) ** 2, (value_clipped - target) ** 2))


class PPOParams(NamedTuple):
    actor: Dict
    critic: Dict


class PPOOptState(NamedTuple):
    actor: optax.OptState
    critic: optax.OptState


def make_optimizer(lr: float, max_grad_norm: float) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(max_grad_norm), optax.adam(lr, eps=1e-5))


def time_chunks(batch: PPOBatch, carries: jax.Array, chunk: int) -> PPOBatch:
    """Recurrent batch `[T, E, ...]` -> `[L, (T / L) * E, ...]` (L = `chunk`): every env's rollout
    cut into T / L sequences of L steps, each replayed from the hidden state that entered its first
    step in the rollout (`carries [T, E, N, H]`, `Transition.carry`; MAPPO's `data_chunk_length`).
    The chunks then take the place of envs: `env_minibatches` groups them. Before any update the
    replay reproduces the rollout's log-probs, as the whole-rollout replay does."""
    steps = batch.obs.shape[0]

    def cut(x):   # [T, E, ...] -> [L, T/L * E, ...], chunk-major then env
        x = x.reshape((steps // chunk, chunk) + x.shape[1:])
        x = jnp.swapaxes(x, 0, 1)
        return x.reshape((chunk, -1) + x.shape[3:])

    carry0 = carries[::chunk].reshape((-1,) + carries.shape[2:])   # [T/L * E, N, H]
    return jax.tree_util.tree_map(cut, batch._replace(carry0=()))._replace(carry0=carry0)


def env_minibatches(batch: PPOBatch, perm: jax.Array, num_minibatches: int) -> PPOBatch:
    """Recurrent batch `[T, E, ...]` -> `[M, T, E/M, ...]`: the envs `perm [E]` in M groups
    (`carry0 [E, N, H] -> [M, E/M, N, H]`)."""
    num_envs = perm.shape[0]
    per = num_envs // num_minibatches

    def split_time_major(x):
        x = x[:, perm]
        return jnp.swapaxes(x.reshape((x.shape[0], num_minibatches, per) + x.shape[2:]), 0, 1)

    carry0 = batch.carry0[perm].reshape((num_minibatches, per) + batch.carry0.shape[1:])
    steps = jax.tree_util.tree_map(split_time_major, batch._replace(carry0=()))
    return steps._replace(carry0=carry0)


def flatten_steps(batch: PPOBatch) -> PPOBatch:
    """Recurrent minibatch `[T, e, ...]` -> the losses' flat `[T * e, ...]` (no first / carry0)."""
    steps = batch._replace(first=(), carry0=())
    return jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), steps)


def recurrent_log_prob_entropy(policy, actor_params, batch: PPOBatch):
    """Replay a recurrent minibatch `[T, e, ...]` from `batch.carry0`: `-> ([T * e, N], [T * e, N])`."""
    log_prob, entropy = sequence_log_prob_entropy(
        policy, actor_params, batch.carry0, batch.obs, batch.avail, batch.action, batch.first)
    flat = lambda x: x.reshape((-1,) + x.shape[2:])  # noqa: E731
    return flat(log_prob), flat(entropy)


def make_ppo_update(policy, critic_net, settings: PPOSettings, batch_size: int, policy_loss: Callable):
    """Build `update(params, opt_state, batch, key) -> (params, opt_state, metrics)` for batches of
    `batch_size` (= NUM_ENVS * ROLLOUT_LEN) steps; `policy_loss(log_prob, entropy, batch, settings)`."""
    actor_tx = make_optimizer(settings.lr, settings.max_grad_norm)
    critic_tx = make_optimizer(settings.lr, settings.max_grad_norm)
    mb = settings.minibatch_size
    num_mb = batch_size // mb
    recurrent = policy.recurrent

    def actor_objective(actor_params, batch):
        if recurrent:
            log_prob, entropy = recurrent_log_prob_entropy(policy, actor_params, batch)
            batch = flatten_steps(batch)
        else:
            log_prob, entropy = jax.vmap(policy.log_prob_entropy, in_axes=(None, 0, 0, 0))(
                actor_params, batch.obs, batch.avail, batch.action)
        return policy_loss(log_prob, entropy, batch, settings)

    def critic_objective(critic_params, batch):
        if recurrent:
            batch = flatten_steps(batch)
        value = jax.vmap(lambda s: critic_net.apply(critic_params, s))(batch.global_state)
        loss = settings.value_coef * value_loss(value, batch.value_old, batch.target, settings.value_clip)
        return loss, {"ppo/value_loss": loss}

    def minibatch_step(carry, batch):
        params, opt = carry
        (_, a_metrics), a_grads = jax.value_and_grad(actor_objective, has_aux=True)(params.actor, batch)
        (_, c_metrics), c_grads = jax.value_and_grad(critic_objective, has_aux=True)(params.critic, batch)
        a_up, a_opt = actor_tx.update(a_grads, opt.actor, params.actor)
        c_up, c_opt = critic_tx.update(c_grads, opt.critic, params.critic)
        params = PPOParams(optax.apply_updates(params.actor, a_up), optax.apply_updates(params.critic, c_up))
        metrics = dict(a_metrics, **c_metrics, **{"ppo/grad_norm": optax.global_norm(a_grads)})
        return (params, PPOOptState(a_opt, c_opt)), metrics

    def epoch(carry, key):
        params, opt, batch = carry
        if recurrent:
            num_seqs = batch.carry0.shape[0]   # envs, or time chunks with RNN_CHUNK
            shuffled = env_minibatches(batch, jax.random.permutation(key, num_seqs), num_mb)
        else:
            perm = jax.random.permutation(key, batch_size)
            shuffled = jax.tree_util.tree_map(lambda x: x[perm].reshape((num_mb, mb) + x.shape[1:]), batch)
        (params, opt), metrics = jax.lax.scan(minibatch_step, (params, opt), shuffled)
        return (params, opt, batch), metrics

    def init(params: PPOParams) -> PPOOptState:
        return PPOOptState(actor_tx.init(params.actor), critic_tx.init(params.critic))

    def update(params: PPOParams, opt: PPOOptState, batch: PPOBatch, key):
        (params, opt, _), metrics = jax.lax.scan(
            epoch, (params, opt, batch), jax.random.split(key, settings.epochs))
        return params, opt, jax.tree_util.tree_map(jnp.mean, metrics)

    return init, update
