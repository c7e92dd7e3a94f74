"""The implicit reward model (IPL in Q-space, with a linear mixer) and the rewards it gives PPO.

Per episode (steps t = 0..L-1, o_{t+1} the observation each step reached):

    Q_tot(s_t, a_t) = sum_i w_i q_i(o_{i,t}, a_{i,t}) + w           (mixer shared with V_tot)
    V_tot(s)        = sum_i w_i v_i(o_i) + w
    R_t             = Q_tot(s_t, a_t) - gamma * (1 - term_t) * V_tot(s_{t+1})
                      (termination: V(s_{t+1}) = 0; truncation keeps V(s_{t+1}))
    S(sigma)        = sum_t gamma_P^t R_t                              (discounted implicit return)

`gamma_P` is PREF_GAMMA, by default GAMMA (the paper's P_R); PREF_GAMMA=1 is the plain sum, so
late steps of long episodes weigh as much as early ones in the label's logit.

Q-step (q_i and the mixer; v fixed): Bradley-Terry cross-entropy of the labels plus the chi^2
regulariser, i.e. maximising the concave phi(R) = -chi2_coef * R^2 on every step of the pair
episodes (IPL's `c * mean(r^2)`):

    L_Q = mean_pairs BCE(sigmoid(S(a) - S(b)), p_a_better) + chi2_coef * mean_steps R_t^2
          [+ local_chi2_coef * mean_{steps, agents} r_{i,t}^2]

The bracketed term is an option (`LOCAL_CHI2_COEF`, default 0, not in the paper): BT and chi^2 on R
constrain only the mixed reward, so the split of R into local r_i (which the local advantage
streams read) is otherwise free; the same concave phi on each r_i prefers small local rewards.

V-step (v_i; q and mixer fixed): the Extreme-V (Gumbel) loss of XQL / Div99 on the same steps,
with z = (Q_tot - V_tot) / beta clipped above at `ev_clip` and the exponent max-normalised:

    m   = stop_grad(max(max z, -1))
    L_V = mean_steps [exp(z - m) - z exp(-m) - exp(-m)]        (= exp(-m) J(v|q), same minimiser)

whose minimiser is V_tot = beta log E_a[exp(Q_tot / beta)]. Algorithm 1: `rm_steps` rounds of
(Q-step, V-step), each on a fresh minibatch of `rm_pairs` labelled pairs.

Rewards for PPO (on the rollout batch): global R_t as above and local
`r_i = q_i(o_{i,t}, a_{i,t}) - gamma (1 - term_t) v_i(o_{i,t+1})`, with the mixer weights at s_t
and the mixer's constant `c_t = w(s_t) - gamma (1 - term_t) w(s_{t+1})` computed from the mixer
bias alone (= `w (1 - gamma (1 - term_t))` for the linear mixer), so `R_t - sum_i w_i r_i - c_t`
is zero exactly when Proposition 4.2's decomposition holds (linear mixer, right local rewards).

Settings: `RewardModelSettings` (RM_*, BETA, CHI2_COEF, EV_CLIP, MIXER, PREF_GAMMA, ...), the
reward models' keys (SL-MAPPO's BT ensemble reads RM_HIDDEN and RM_LR of them); the MDP's GAMMA
and SHARE_PARAMS come as arguments.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, NamedTuple, Optional

import chex
import jax
import jax.numpy as jnp
import optax

from envs.core import ACTION_BOUND
from imap_jax import networks
from imap_jax.keys import Section, need
from imap_jax.rollout import EpisodeBatch, Transition

MIN_DENOM = 1.0
MIXERS = ("linear", "hyper")
V_DATA = ("pairs", "rollout")


@dataclass(frozen=True)
class RewardModelSettings(Section):
    """The IPL reward model's keys (Appendix C where the paper gives them)."""

    rm_lr: float = 3e-4
    rm_hidden: int = 128  # not in the paper; 256 costs ~3x the update time on CPU (docs/trainer.md)
    rm_tau: float = 0.005       # Polyak rate of the reward model's target q/v (XQL); 1 = Algorithm 1 literal
    rm_input_norm: bool = True  # LayerNorm on q_i / v_i inputs (not in the paper)
    rm_out_scale: float = 0.01  # q_i / v_i output-layer init scale: implicit rewards start near 0
    rm_v_data: str = "rollout"  # V-step data: "rollout" (collected transitions D, the paper) | "pairs"
    beta: float = 2.0
    chi2_coef: float = 0.5
    local_chi2_coef: float = 0.0
    ev_clip: float = 7.0
    mixer: str = "linear"
    mixer_eps: float = 0.01
    pref_gamma: Optional[float] = None  # discount of the BT logit's sum; None = GAMMA (the paper), 1 = plain sum

    def check(self) -> None:
        need(self.rm_hidden >= 1, f"RM_HIDDEN={self.rm_hidden} must be at least 1.")
        for key in ("rm_lr", "rm_out_scale", "beta", "mixer_eps", "ev_clip"):
            need(getattr(self, key) > 0, f"{key.upper()}={getattr(self, key)} must be positive.")
        for key in ("chi2_coef", "local_chi2_coef"):
            need(getattr(self, key) >= 0, f"{key.upper()}={getattr(self, key)} must be >= 0.")
        need(self.rm_v_data in V_DATA, f"RM_V_DATA={self.rm_v_data} is unknown; choose pairs or rollout.")
        need(0.0 < self.rm_tau <= 1.0, f"RM_TAU={self.rm_tau} must be in (0, 1] (1 = no target networks).")
        need(self.mixer in MIXERS, f"MIXER={self.mixer} is unknown; choose linear or hyper.")
        need(self.pref_gamma is None or 0.0 < self.pref_gamma <= 1.0,
             f"PREF_GAMMA={self.pref_gamma} must be in (0, 1] (1 = undiscounted BT logit).")


class RewardOut(NamedTuple):
    """Rewards of a rollout batch `[T, E, ...]` as seen by the advantage stage."""

    global_reward: jax.Array            # [T, E]    R_t
    local_reward: Optional[jax.Array]   # [T, E, N] r_{i,t} (None: the source has no local rewards)
    weights: Optional[jax.Array]        # [T, E, N] mixer weights w_i at s_t
    residual: Optional[jax.Array]       # [T, E]    c_t = b(s_t) - gamma (1 - d_t) b(s_{t+1}), mixer bias b
    q_minus_v: Optional[jax.Array]      # [T, E]    Q_tot(s_t, a_t) - V_tot(s_t) (for AWBC losses)


class IPLParams(NamedTuple):
    q: Dict
    v: Dict
    mixer: Dict


class IPLState(NamedTuple):
    params: IPLParams
    q_opt: optax.OptState   # optimiser of (q, mixer)
    v_opt: optax.OptState   # optimiser of v
    target: IPLParams       # Polyak copies (RM_TAU); equal to params when RM_TAU = 1


def discounted_sum(x: jax.Array, mask: jax.Array, gamma: float) -> jax.Array:
    """`sum_t gamma^t x_t` over valid steps. `x, mask [..., L] -> [...]`."""
    chex.assert_equal_shape([x, mask])
    disc = gamma ** jnp.arange(x.shape[-1], dtype=jnp.float32)
    return jnp.sum(jnp.where(mask, x * disc, 0.0), axis=-1)


def bt_loss(logit: jax.Array, p_a_better: jax.Array, valid: jax.Array) -> jax.Array:
    """Bradley-Terry cross-entropy, mean over valid pairs. `logit = S(a) - S(b)`, all `[P]`."""
    chex.assert_rank(logit, 1)
    chex.assert_equal_shape([logit, p_a_better, valid])
    nll = -(p_a_better * jax.nn.log_sigmoid(logit) + (1.0 - p_a_better) * jax.nn.log_sigmoid(-logit))
    return jnp.sum(jnp.where(valid, nll, 0.0)) / jnp.maximum(jnp.sum(valid), MIN_DENOM)


def chi2_penalty(reward: jax.Array, mask: jax.Array, coef: float) -> jax.Array:
    """`coef * mean(R^2)` over valid steps (minus the concave regulariser phi)."""
    chex.assert_equal_shape([reward, mask])
    return coef * jnp.sum(jnp.where(mask, reward ** 2, 0.0)) / jnp.maximum(jnp.sum(mask), MIN_DENOM)


def extreme_v_loss(q_tot: jax.Array, v_tot: jax.Array, mask: jax.Array, beta: float,
                   clip: float) -> jax.Array:
    """Max-normalised Gumbel regression loss on V (q is treated as a constant). All `[...]`."""
    chex.assert_equal_shape([q_tot, v_tot, mask])
    z = (jax.lax.stop_gradient(q_tot) - v_tot) / beta
    z = jnp.minimum(z, clip)
    max_z = jax.lax.stop_gradient(jnp.maximum(jnp.max(jnp.where(mask, z, -jnp.inf)), -1.0))
    per = jnp.exp(z - max_z) - z * jnp.exp(-max_z) - jnp.exp(-max_z)
    return jnp.sum(jnp.where(mask, per, 0.0)) / jnp.maximum(jnp.sum(mask), MIN_DENOM)


class IPLRewardModel:
    """Local q_i, v_i and the mixer; `init`, `update` (Algorithm 1's inner loop) and `rewards`."""

    uses_preferences = True
    has_local = True

    def __init__(self, env, settings: RewardModelSettings, gamma: float, share_params: bool):
        self.env = env
        self.uses_transitions = settings.rm_v_data == "rollout"   # the V-step on collected transitions D
        self.gamma = gamma
        self.pref_gamma = gamma if settings.pref_gamma is None else settings.pref_gamma
        self.beta = settings.beta
        self.chi2_coef = settings.chi2_coef
        self.local_chi2_coef = settings.local_chi2_coef
        self.ev_clip = settings.ev_clip
        self.tau = settings.rm_tau
        self.num_agents = env.num_agents
        hidden = (settings.rm_hidden, settings.rm_hidden)
        self.q_net = networks.LocalQ(hidden, env.num_actions, env.discrete, share_params,
                                     settings.rm_out_scale, settings.rm_input_norm)
        self.v_net = networks.LocalV(hidden, share_params, settings.rm_out_scale, settings.rm_input_norm)
        if settings.mixer == "linear":
            self.mixer_net = networks.LinearMixer(env.num_agents, settings.mixer_eps)
        else:
            self.mixer_net = networks.HyperMixer(env.num_agents, eps=settings.mixer_eps)
        self.q_tx = optax.adam(settings.rm_lr)
        self.v_tx = optax.adam(settings.rm_lr)

    # -- network application, any leading axes ------------------------------------------------
    def _action_in(self, action):
        """q_i sees the action the env executed: one-hot (discrete) or clipped to the bounds."""
        if self.env.discrete:
            return jax.nn.one_hot(action, self.env.num_actions)
        return jnp.clip(action, -ACTION_BOUND, ACTION_BOUND)

    def local_q(self, params, obs, action):
        """`obs [..., N, O], action [..., N, A] | [..., N] -> [..., N]`."""
        lead = obs.shape[:-2]
        flat_obs = obs.reshape((-1,) + obs.shape[-2:])
        act_in = self._action_in(action)
        flat_act = act_in.reshape((-1,) + act_in.shape[len(lead):])
        out = jax.vmap(lambda o, a: self.q_net.apply(params, o, a))(flat_obs, flat_act)
        return out.reshape(lead + (self.num_agents,))

    def local_v(self, params, obs):
        """`obs [..., N, O] -> [..., N]`."""
        lead = obs.shape[:-2]
        flat = obs.reshape((-1,) + obs.shape[-2:])
        return jax.vmap(lambda o: self.v_net.apply(params, o))(flat).reshape(lead + (self.num_agents,))

    def mixer_weights(self, params, global_state):
        """`global_state [..., S] -> (w [..., N], bias [...])`."""
        lead = global_state.shape[:-1]
        flat = global_state.reshape((-1, global_state.shape[-1]))
        w, b = jax.vmap(lambda s: self.mixer_net.apply(params, s))(flat)
        return w.reshape(lead + (self.num_agents,)), b.reshape(lead)

    # -- init ----------------------------------------------------------------------------------
    def init(self, key) -> IPLState:
        key_q, key_v, key_m = jax.random.split(key, 3)
        n, o = self.num_agents, self.env.obs_size
        obs = jnp.zeros((n, o))
        act = jnp.zeros((n, self.env.num_actions if self.env.discrete else self.env.action_size))
        params = IPLParams(
            q=self.q_net.init(key_q, obs, act), v=self.v_net.init(key_v, obs),
            mixer=self.mixer_net.init(key_m, jnp.zeros((self.env.state_size,))),
        )
        return IPLState(params, self.q_tx.init((params.q, params.mixer)), self.v_tx.init(params.v), params)

    # -- the pieces of the losses ---------------------------------------------------------------
    def implicit_rewards(self, params: IPLParams, obs, action, next_obs, global_state,
                         next_global_state, terminated):
        """`R_t`, `Q_tot(s_t,a_t)`, `V_tot(s_t)`, local q, local v(o'), weights; leading axes `[...]`."""
        q = self.local_q(params.q, obs, action)
        v_next = self.local_v(params.v, next_obs)
        w, b = self.mixer_weights(params.mixer, global_state)
        w_next, b_next = self.mixer_weights(params.mixer, next_global_state)
        not_term = 1.0 - terminated.astype(jnp.float32)
        q_tot = networks.mix((w, b), q)
        v_tot_next = networks.mix((w_next, b_next), v_next)
        reward = q_tot - self.gamma * not_term * v_tot_next
        return reward, q_tot, q, v_next, (w, b)

    def q_loss(self, q_and_mixer, v_params, episodes_a: EpisodeBatch, episodes_b: EpisodeBatch,
               p_a_better, valid):
        """Q-step loss on `P` pairs. Returns `(loss, metrics)`."""
        params = IPLParams(q_and_mixer[0], v_params, q_and_mixer[1])

        def rewards(ep):
            r, _, q, v_next, _ = self.implicit_rewards(params, ep.obs, ep.action, ep.next_obs,
                                                       ep.global_state, ep.next_global_state, ep.terminated)
            not_term = 1.0 - ep.terminated.astype(jnp.float32)
            return r, q - self.gamma * not_term[..., None] * v_next      # [P, L], [P, L, N]

        (r_a, local_a), (r_b, local_b) = rewards(episodes_a), rewards(episodes_b)
        s_a = discounted_sum(r_a, episodes_a.mask, self.pref_gamma)   # PREF_GAMMA (default GAMMA)
        s_b = discounted_sum(r_b, episodes_b.mask, self.pref_gamma)
        logit = s_a - s_b
        pref = bt_loss(logit, p_a_better, valid)
        step_mask = jnp.concatenate([episodes_a.mask & valid[:, None], episodes_b.mask & valid[:, None]])
        reg = chi2_penalty(jnp.concatenate([r_a, r_b]), step_mask, self.chi2_coef)
        if self.local_chi2_coef > 0:      # the same phi on every agent's r_i (not in the paper)
            local = jnp.concatenate([local_a, local_b])
            reg = reg + chi2_penalty(local, jnp.broadcast_to(step_mask[..., None], local.shape),
                                     self.local_chi2_coef)
        correct = jnp.where(p_a_better > 0.5, logit > 0, jnp.where(p_a_better < 0.5, logit < 0, True))
        acc = jnp.sum(jnp.where(valid, correct, False)) / jnp.maximum(jnp.sum(valid), MIN_DENOM)
        return pref + reg, {"rm/pref_loss": pref, "rm/chi2": reg, "rm/pref_acc": acc,
                            "rm/valid_pairs": jnp.sum(valid).astype(jnp.float32)}

    def v_loss(self, v_params, q_params, mixer_params, episodes: EpisodeBatch, valid):
        """V-step (Extreme-V) loss on the steps of `episodes` (`[P', L, ...]`)."""
        return self.v_loss_on(v_params, q_params, mixer_params, episodes.obs, episodes.action,
                              episodes.global_state, episodes.mask & valid[:, None])

    def v_loss_on(self, v_params, q_params, mixer_params, obs, action, global_state, mask):
        """Extreme-V loss on any steps: `obs [..., N, O]`, `action`, `global_state [..., S]`, `mask [...]`."""
        q = self.local_q(q_params, obs, action)
        v = self.local_v(v_params, obs)
        w, b = self.mixer_weights(jax.lax.stop_gradient(mixer_params), global_state)
        return extreme_v_loss(networks.mix((w, b), q), networks.mix((w, b), v), mask, self.beta, self.ev_clip)

    # -- Algorithm 1's reward-model step ---------------------------------------------------------
    def _polyak(self, target, online):
        if self.tau >= 1.0:
            return online
        return jax.tree_util.tree_map(lambda t, o: (1.0 - self.tau) * t + self.tau * o, target, online)

    def update_step(self, state: IPLState, episodes_a: EpisodeBatch, episodes_b: EpisodeBatch,
                    p_a_better, valid, transitions=None):
        """One Q-step then one V-step on a minibatch of pairs (the V-step on `transitions`
        `(obs [M, N, O], action [M, N, ...], global_state [M, S])` instead when given).

        Q-step: `R = Q_tot(online q, mixer) - gamma V_tot(target v)'`; V-step: online v towards
        the soft maximum of the target q (mixed by the target mixer). After each step its networks'
        targets move by `tau` (RM_TAU; 1 = the online networks themselves, Algorithm 1 as written).
        """
        params, target = state.params, state.target
        (_, metrics), grads = jax.value_and_grad(self.q_loss, has_aux=True)(
            (params.q, params.mixer), target.v, episodes_a, episodes_b, p_a_better, valid)
        updates, q_opt = self.q_tx.update(grads, state.q_opt)
        q_params, mixer_params = optax.apply_updates((params.q, params.mixer), updates)
        target_q, target_mixer = self._polyak((target.q, target.mixer), (q_params, mixer_params))

        if transitions is None:           # RM_V_DATA=pairs: the steps of both episodes of every pair
            both = jax.tree_util.tree_map(lambda x, y: jnp.concatenate([x, y]), episodes_a, episodes_b)
            both_valid = jnp.concatenate([valid, valid])
            ev, v_grads = jax.value_and_grad(self.v_loss)(params.v, target_q, target_mixer, both, both_valid)
        else:                             # RM_V_DATA=rollout: a minibatch of collected transitions (D)
            obs, action, global_state = transitions   # no labelled pair this round: no V-step either
            mask = jnp.broadcast_to(jnp.any(valid), obs.shape[:-2])
            ev, v_grads = jax.value_and_grad(self.v_loss_on)(
                params.v, target_q, target_mixer, obs, action, global_state, mask)
        v_updates, v_opt = self.v_tx.update(v_grads, state.v_opt)
        v_params = optax.apply_updates(params.v, v_updates)
        target_v = self._polyak(target.v, v_params)
        metrics = dict(metrics, **{"rm/extreme_v": ev})
        return IPLState(IPLParams(q_params, v_params, mixer_params), q_opt, v_opt,
                        IPLParams(target_q, target_v, target_mixer)), metrics

    def rewards(self, state: IPLState, traj: Transition) -> RewardOut:
        """Implicit global and local rewards of a rollout batch `[T, E, ...]`."""
        params = state.params._replace(v=state.target.v)   # the v the Q-step fitted R with
        reward, q_tot, q, v_next, (w, b) = self.implicit_rewards(
            params, traj.obs, traj.action, traj.next_obs, traj.global_state,
            traj.next_global_state, traj.terminated)
        not_term = 1.0 - traj.terminated.astype(jnp.float32)
        local = q - self.gamma * not_term[..., None] * v_next
        _, b_next = self.mixer_weights(params.mixer, traj.next_global_state)
        residual = b - self.gamma * not_term * b_next     # from the mixer alone, not R - sum w r
        v_tot = networks.mix((w, b), self.local_v(params.v, traj.obs))
        return RewardOut(reward, local, w, residual, q_tot - v_tot)
