"""Online-IPL's policy extraction: advantage-weighted behaviour cloning (policy loss `awbc`).

Paper Appendix B.2 (Online-IPL), after OMIGA / ComaDICE / MAPL: each decentralised actor maximises

    E_{(s, a) ~ D} [ log pi_i(a_i | o_i) * exp((Q_tot(s, a) - V_tot(s)) / beta) ]

with `Q_tot`, `V_tot` the IPL value functions learned online (the `implicit_ipl` source, whose
`RewardOut.q_minus_v` the trainer puts in `PPOBatch.q_minus_v`) and `D` the current rollout
batch. `beta` is the config's `BETA`, the same temperature as IPL's Extreme-V step, whose
minimiser `V_tot = beta log E_a exp(Q_tot / beta)` makes `pi ∝ mu exp((Q_tot - V_tot) / beta)` the
policy this loss fits. Not in the paper: `AWBC_BETA` gives the weights a temperature of their
own (None = BETA), and `AWBC_NORM=true` divides `Q_tot - V_tot` by its std over the rollout
batch first, so the temperature is in units of the batch's spread. As in IQL / OMIGA the weight
is clipped above (`MAX_WEIGHT`), computed as `exp(min(z, log MAX_WEIGHT))` so it never
overflows, and carries no gradient.

Minimised (same shape conventions as `ppo.ppo_actor_loss`):

    L = -mean_t sum_i [ w_t log pi_i(a_{i,t} | o_{i,t}) + ent_coef H_i ],   w_t = min(exp(z_t), MAX_WEIGHT)

The entropy bonus is the same one every PPO variant gets (set `ENT_COEF=0` for the literal
objective). The importance ratio, clipping and advantages are not used.
"""
from __future__ import annotations

import math
from typing import Optional

import jax
import jax.numpy as jnp

MAX_WEIGHT = 100.0  # IQL / OMIGA-style clip of the exponentiated advantage
NORM_EPS = 1e-8


def temperature(awbc_beta: Optional[float], beta: float) -> float:
    """The weights' temperature: AWBC_BETA, or BETA (the Extreme-V temperature; the paper's one
    beta) when AWBC_BETA is None."""
    return beta if awbc_beta is None else awbc_beta


def normalize_q_minus_v(q_minus_v: jax.Array) -> jax.Array:
    """AWBC_NORM: `Q_tot - V_tot` over the batch's std (`[T, E] -> [T, E]`, mean kept), so the
    temperature is in units of the batch's spread instead of the implicit reward's scale."""
    return q_minus_v / (jnp.std(q_minus_v) + NORM_EPS)


def awbc_weights(q_minus_v: jax.Array, beta: float, max_weight: float = MAX_WEIGHT) -> jax.Array:
    """`min(exp((Q_tot - V_tot) / beta), max_weight)`, no gradient. `[B] -> [B]`."""
    z = jax.lax.stop_gradient(q_minus_v) / beta
    return jnp.exp(jnp.minimum(z, math.log(max_weight)))


def awbc_actor_loss(log_prob, entropy, batch, settings, beta: float):
    """Weighted behaviour cloning of every agent's own action. `log_prob, entropy [B, N]`,
    `batch.q_minus_v [B]`, `settings.ent_coef` (PPOSettings), weights at the temperature `beta`
    (`temperature(AWBC_BETA, BETA)`, bound by the trainer); returns `(loss, metrics)`."""
    weight = awbc_weights(batch.q_minus_v, beta)
    per_agent = weight[:, None] * log_prob + settings.ent_coef * entropy
    loss = -jnp.mean(jnp.sum(per_agent, axis=-1))
    metrics = {
        "ppo/actor_loss": loss,
        "ppo/entropy": jnp.mean(entropy),
        "awbc/weight_mean": jnp.mean(weight),
        "awbc/clip_frac": jnp.mean((batch.q_minus_v / beta >= math.log(MAX_WEIGHT)).astype(jnp.float32)),
    }
    return loss, metrics
