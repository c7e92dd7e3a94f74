"""SL-MAPPO's explicit reward model: a Christiano / PEBBLE (BPref) Bradley-Terry ensemble.

The reward source `learned_bt` (see `algorithms.py`). An ensemble of `ENSEMBLE_SIZE` MLPs, each
mapping the GLOBAL state and the JOINT action of a step to a bounded reward:

    x_t          = [s_t, a_{1,t}, ..., a_{N,t}]            (discrete actions one-hot, continuous
                                                          actions clipped to the env's bounds)
    r_m(x_t)     = tanh(MLP_m(x_t)) in (-1, 1)            m = 1..M (M = ENSEMBLE_SIZE)
    S_m(sigma)   = sum_t r_m(x_t)                         (plain sum over the episode's steps)
    L(psi)       = sum_m mean_pairs BCE(sigmoid(S_m(a) - S_m(b)), p_a_better)

Choices (documented in docs/baselines.md):
- Input (global state, joint action), the paper's `R_psi(s_t, a_t)` (Appendix B.2, SL-MAPPO):
  one TEAM reward, which MAPPO then uses as the global reward with one global advantage.
- Plain (undiscounted) sums, as in BPref's `r_hat_member(...).sum(axis=1)`: the rule judge
  compares undiscounted episode returns, so a per-step reward that sums to the true return is
  exactly representable. (IMAP's IPL model discounts because its implicit reward telescopes in
  Q-space; the BT model has no such reason.)
- Soft labels: the BCE takes `p_a_better` as a probability, so a tie labelled 0.5 (`TIES=half`,
  or a soft judge) pulls the two sums together; invalid pairs are masked out.
- Every member sees the same minibatch of pairs (BPref shuffles one buffer per member; here
  each reward-model step draws a fresh minibatch) and differs by its initialisation.
- PPO's per-step reward is the ensemble mean `mean_m r_m(x_t)` on the rollout batch.
"""
from __future__ import annotations

from typing import Dict, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from envs.core import ACTION_BOUND
from imap_jax import networks
from imap_jax.reward_model import MIN_DENOM, RewardOut, bt_loss
from imap_jax.rollout import EpisodeBatch, Transition

ENSEMBLE_SIZE = 3  # BPref's default `ensemble_size`


class BTMember(nn.Module):
    """One ensemble member. `x [..., S + N A'] -> r [...]` in (-1, 1)."""

    hidden: tuple

    @nn.compact
    def __call__(self, x):
        return jnp.tanh(networks.MLP(self.hidden, 1, 1.0, nn.leaky_relu)(x)[..., 0])


class BTState(NamedTuple):
    params: Dict            # every leaf with a leading [M] ensemble axis
    opt: optax.OptState


def segment_returns(step_rewards: jax.Array, mask: jax.Array) -> jax.Array:
    """Plain sum over valid steps. `step_rewards [..., P, L], mask [P, L] -> [..., P]`."""
    return jnp.sum(jnp.where(mask, step_rewards, 0.0), axis=-1)


def ensemble_bt_loss(sum_a: jax.Array, sum_b: jax.Array, p_a_better: jax.Array, valid: jax.Array):
    """Sum over members of each member's mean BT cross-entropy. `sum_a, sum_b [M, P]; p, valid [P]`."""
    per_member = jax.vmap(lambda a, b: bt_loss(a - b, p_a_better, valid))(sum_a, sum_b)
    return jnp.sum(per_member), per_member


class BTRewardModel:
    """The `learned_bt` reward source: `init`, `update_step` (one Adam step on a minibatch of
    labelled episode pairs) and `rewards` (ensemble-mean per-step rewards of a rollout batch)."""

    uses_preferences = True
    has_local = False
    uses_transitions = False

    def __init__(self, env, settings, ensemble_size: int = ENSEMBLE_SIZE):
        """`settings`: a `reward_model.RewardModelSettings` (its RM_HIDDEN and RM_LR)."""
        self.env = env
        self.ensemble_size = ensemble_size
        self.net = BTMember((settings.rm_hidden, settings.rm_hidden))
        self.tx = optax.adam(settings.rm_lr)
        width = env.num_actions if env.discrete else env.action_size
        self.input_size = env.state_size + env.num_agents * width

    # -- inputs and predictions, any leading axes -----------------------------------------------
    def features(self, global_state: jax.Array, action: jax.Array) -> jax.Array:
        """`global_state [..., S], action [..., N, A] | [..., N] -> [..., S + N A']`."""
        if self.env.discrete:
            act = jax.nn.one_hot(action, self.env.num_actions)
        else:
            act = jnp.clip(action, -ACTION_BOUND, ACTION_BOUND)
        joint = act.reshape(act.shape[:-2] + (-1,))
        return jnp.concatenate([global_state, joint.astype(global_state.dtype)], axis=-1)

    def member_rewards(self, params, global_state, action) -> jax.Array:
        """Every member's per-step reward. `-> [M, ...]` (leading axes of `global_state`)."""
        x = self.features(global_state, action)
        return jax.vmap(lambda p: self.net.apply(p, x))(params)

    # -- the reward-source interface ------------------------------------------------------------
    def init(self, key) -> BTState:
        keys = jax.random.split(key, self.ensemble_size)
        params = jax.vmap(lambda k: self.net.init(k, jnp.zeros((self.input_size,))))(keys)
        return BTState(params, self.tx.init(params))

    def loss(self, params, episodes_a: EpisodeBatch, episodes_b: EpisodeBatch, p_a_better, valid):
        """`-> (loss, metrics)` on `P` pairs of episodes `[P, L, ...]`."""
        sum_a = segment_returns(self.member_rewards(params, episodes_a.global_state, episodes_a.action),
                                episodes_a.mask)
        sum_b = segment_returns(self.member_rewards(params, episodes_b.global_state, episodes_b.action),
                                episodes_b.mask)
        total, per_member = ensemble_bt_loss(sum_a, sum_b, p_a_better, valid)
        logit = jnp.mean(sum_a - sum_b, axis=0)
        correct = jnp.where(p_a_better > 0.5, logit > 0, jnp.where(p_a_better < 0.5, logit < 0, True))
        acc = jnp.sum(jnp.where(valid, correct, False)) / jnp.maximum(jnp.sum(valid), MIN_DENOM)
        return total, {"rm/pref_loss": jnp.mean(per_member), "rm/pref_acc": acc,
                       "rm/valid_pairs": jnp.sum(valid).astype(jnp.float32)}

    def update_step(self, state: BTState, episodes_a: EpisodeBatch, episodes_b: EpisodeBatch,
                    p_a_better, valid, transitions=None):
        """One Adam step of every member on the same minibatch of pairs (no transitions read)."""
        del transitions
        (_, metrics), grads = jax.value_and_grad(self.loss, has_aux=True)(
            state.params, episodes_a, episodes_b, p_a_better, valid)
        updates, opt = self.tx.update(grads, state.opt)
        return BTState(optax.apply_updates(state.params, updates), opt), metrics

    def rewards(self, state: BTState, traj: Transition) -> RewardOut:
        """Ensemble-mean reward of each step of a rollout batch `[T, E]` as the global reward."""
        reward = jnp.mean(self.member_rewards(state.params, traj.global_state, traj.action), axis=0)
        return RewardOut(reward, None, None, None, jnp.zeros_like(reward))
