"""Advantages: global GAE on R_t for the centralised critic, local GAE on delta_i for each actor.

Notation per step t of a rollout `[T, E]`: critic values `V_t = V(s_t)`, `V'_t = V(s_{t+1})`
(s_{t+1} = the state the step reached, so a truncated step bootstraps from `final_obs`),
`d_t = terminated_t` (stops bootstrapping), `e_t = terminated_t | truncated_t` (stops the GAE
recursion: step t+1 belongs to another episode).

    global delta   D_t = R_t + gamma (1 - d_t) V'_t - V_t
    GAE            A_t = D_t + gamma lambda (1 - e_t) A_{t+1}      (A_T = 0 past the rollout)

Local deltas (with the linear mixer, R_t = sum_i w_i r_{i,t} + c_t, c_t = w (1 - gamma (1 - d_t))):

    exact (default)  delta_i = r_i + (gamma (1 - d_t) V'_t - V_t) / (n w_i)
    paper (literal)  delta_i = r_i + (gamma / w_i) ((1 - d_t) V'_t - V_t)

Exact form: sum_i w_i delta_i = sum_i w_i r_i + gamma (1 - d_t) V'_t - V_t = D_t - c_t, and GAE
is linear, so A_t = sum_i w_i A_{i,t} + C_t with C_t = c_t + gamma lambda (1 - e_t) C_{t+1}: the
paper's `(1 - gamma) w` constant becomes a geometric sum to the end of the episode (or rollout),
which does not depend on the actions. The paper's literal form gives
sum_i w_i delta_i = sum_i w_i r_i + n gamma V'_t - n gamma V_t, which is D_t - c_t for every
V, V' only if `n gamma = gamma` and `n gamma = 1`, i.e. `n = 1` and `gamma = 1`, so Proposition
4.2 does not hold for it in general (tests show both).

`prop42_gaps` checks both identities with `c_t` taken from the mixer bias (not as R - sum w r,
which would make the check zero for any local rewards).
"""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp


def gae(delta: jax.Array, episode_end: jax.Array, gamma: float, lam: float) -> jax.Array:
    """Reverse-scan GAE. `delta [T, ...]`, `episode_end [T, ...]` (bool) -> `A [T, ...]`."""
    chex.assert_equal_rank([delta, episode_end])
    chex.assert_equal_shape_prefix([delta, episode_end], 1)
    decay = gamma * lam * (1.0 - episode_end.astype(delta.dtype))

    def back(carry, xs):
        d, k = xs
        carry = d + k * carry
        return carry, carry

    _, adv = jax.lax.scan(back, jnp.zeros_like(delta[0]), (delta, decay), reverse=True)
    return adv


def global_delta(reward, value, next_value, terminated, gamma: float):
    """`D_t = R_t + gamma (1 - d_t) V'_t - V_t`. All `[T, E]`."""
    chex.assert_equal_shape([reward, value, next_value, terminated])
    return reward + gamma * (1.0 - terminated.astype(reward.dtype)) * next_value - value


def local_delta(local_reward, weights, value, next_value, terminated, gamma: float, mode: str):
    """Per-agent deltas. `local_reward, weights [T, E, N]`; `value, next_value, terminated [T, E]`.

    mode 'exact': `r_i + (gamma (1-d) V' - V) / (n w_i)`;
    mode 'paper': `r_i + (gamma / w_i) ((1-d) V' - V)` (the paper's formula as written).
    """
    chex.assert_equal_shape([local_reward, weights])
    chex.assert_equal_shape([value, next_value, terminated])
    chex.assert_equal_shape_prefix([local_reward, value], value.ndim)
    chex.assert_rank(local_reward, value.ndim + 1)
    n = local_reward.shape[-1]
    not_term = 1.0 - terminated.astype(local_reward.dtype)
    if mode == "exact":
        shared = (gamma * not_term * next_value - value)[..., None]
        return local_reward + shared / (n * weights)
    if mode == "paper":
        shared = (not_term * next_value - value)[..., None]
        return local_reward + gamma * shared / weights
    raise ValueError(f"local delta mode must be 'exact' or 'paper', got {mode!r}")


def dual_advantages(rewards, value, next_value, terminated, truncated, gamma: float, lam: float,
                    mode: str):
    """Global and local GAE streams.

    Args:
      rewards: `RewardOut` with `global_reward [T, E]`, `local_reward`, `weights [T, E, N]`
        (local fields may be None: then only the global stream is returned).
      value, next_value: `[T, E]` critic values of s_t and s_{t+1} (denormalised).
      terminated, truncated: `[T, E]` bool.
    Returns:
      `(A_tot [T, E], A_local [T, E, N] or None, returns [T, E] = A_tot + V_t)`.
    """
    episode_end = jnp.logical_or(terminated, truncated)
    delta = global_delta(rewards.global_reward, value, next_value, terminated, gamma)
    adv = gae(delta, episode_end, gamma, lam)
    local = None
    if rewards.local_reward is not None:
        d_local = local_delta(rewards.local_reward, rewards.weights, value, next_value, terminated,
                              gamma, mode)
        local = gae(d_local, episode_end[..., None], gamma, lam)
    return adv, local, adv + value


def residual_gae(residual, terminated, truncated, gamma: float, lam: float):
    """`C_t = c_t + gamma lambda (1 - e_t) C_{t+1}`: the mixer-bias term of Prop. 4.2. `[T, E]`."""
    return gae(residual, jnp.logical_or(terminated, truncated), gamma, lam)


def prop42_gaps(rewards, adv_tot, adv_local, terminated, truncated, gamma: float, lam: float):
    """Proposition 4.2's two identities, as residuals `[T, E]` (zero when it holds):

    reward gap     R_t - sum_i w_i r_i,t - c_t
    advantage gap  A_tot_t - sum_i w_i A_i,t - C_t      (C = GAE of c)

    `rewards.residual` must be c_t from the mixer alone (`IPLRewardModel.rewards` gives
    `b(s_t) - gamma (1 - d_t) b(s_{t+1})`), so wrong local rewards or a state-dependent mixer
    show up here."""
    weights = rewards.weights
    reward_gap = rewards.global_reward - jnp.sum(weights * rewards.local_reward, axis=-1) - rewards.residual
    const = residual_gae(rewards.residual, terminated, truncated, gamma, lam)
    return reward_gap, adv_tot - jnp.sum(weights * adv_local, axis=-1) - const
