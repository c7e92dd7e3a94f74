"""The compiled side of training: `Trainer` (every jit-able piece of a run), `TrainState`, and
`make_train(config) -> train(key)`, pure, one `lax.scan` over iterations.

One iteration (Algorithm 1), all inside `jit`:

    collect: rollout (T steps x E envs) -> Transition [T, E]; finished episodes into the ring
             buffer; pairs of recent episodes sampled for the reward-model steps
    label:   the judge labels the pairs (in jit; a host judge, JUDGE=llm or SPLIT_UPDATE=true,
             labels them between `collect` and `learn` in the host loop, `imap_jax.host.Runner`)
    learn:   reward model (rm_steps x (Q-step, V-step)) -> rewards R_t, r_i -> critic values ->
             dual advantages -> PPO epochs x minibatches -> metrics; then the NaN guard: an
             update whose losses are non-finite or above LOSS_LIMIT, or whose new parameters are
             non-finite, is not applied (`learn` returns its input state) and `finite` is 0

Nothing here touches files, clocks or the judge's host side: the host loop (`imap_jax.host`)
runs chunks of these iterations for progress bars, JSON-lines metrics and checkpoints of the
carried `TrainState`, and `jax.jit(jax.vmap(train))(keys)` trains many seeds at once.
"""
from __future__ import annotations

import functools
from typing import Any, Dict, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import envs
from imap_jax import advantages, algorithms, awbc, networks, ppo, preferences, reward_model
from imap_jax.config import Config, ConfigError
from imap_jax.judges import registry
from imap_jax.judges.settings import JudgeSettings
from imap_jax.rollout import (
    RolloutState, Transition, init_rollout_state, make_rollout, warm_up,
)

TAPE_EPISODES = 2  # default tape length in episode lengths
FINITE_KEY = "finite"   # metric: 1.0 the iteration's update was applied, 0.0 the guard rejected it
LOSS_MARK = "loss"      # metrics whose name contains this are the guarded losses
RETURN_KEY = "train/episode_return"   # metric: mean return of the episodes that ended this iteration


class TrainState(NamedTuple):
    """Everything carried from one iteration to the next (a pytree of arrays; checkpointable)."""

    params: ppo.PPOParams
    opt: ppo.PPOOptState
    value_norm: ppo.ValueNorm
    rm_state: Any
    rollout: RolloutState
    key: jax.Array
    iteration: jax.Array   # [] int32
    pref: preferences.PrefState   # the preference stage's own state (P, the warm-up count)


class TrainStateV1(NamedTuple):
    """The TrainState as checkpoints before the preference stage (2026-12-21) hold it: P and the
    warm-up count in two slots of their own. The same leaves in the same order, so a run folder
    of that code resumes (`older_layouts`)."""

    params: Any
    opt: Any
    value_norm: Any
    rm_state: Any
    rollout: Any
    key: Any
    iteration: Any
    pref: Any = ()
    labelled: Any = ()


def older_layouts(state: TrainState):
    """`state`'s structure as older checkpoints hold it, newest first (for `Checkpointer.restore`)."""
    return [TrainStateV1(*state[:-1], state.pref.buffer, state.pref.labelled)]


class Advantages(NamedTuple):
    """The critic's values and both advantage streams of a rollout batch (`Trainer.advantages`)."""

    raw_value: jax.Array   # [T, E] V(s_t) as the critic outputs it (normalised with VALUE_NORM)
    value: jax.Array       # [T, E] V(s_t) in reward units
    next_value: jax.Array  # [T, E] V(s_{t+1}) in reward units
    adv_tot: jax.Array     # [T, E] A_tot: GAE of the global reward R_t
    adv_local: Any         # [T, E, N] A^loc_i: GAE of the local rewards r_i; None without them
    returns: jax.Array     # [T, E] A_tot + V(s_t), the critic's target
    checks: Dict[str, jax.Array]   # Prop 4.2 residuals `adv/prop42_gap`, `rm/decomp_gap` ([]); {} without w_i


def update_is_finite(metrics: Dict[str, jax.Array], params: Any, loss_limit: float) -> jax.Array:
    """`[]` bool: every loss metric finite with |loss| <= loss_limit, every parameter finite."""
    ok = jnp.array(True)
    for name, value in metrics.items():
        if LOSS_MARK in name:
            ok &= jnp.all(jnp.isfinite(value)) & jnp.all(jnp.abs(value) <= loss_limit)
    for leaf in jax.tree_util.tree_leaves(params):
        ok &= jnp.all(jnp.isfinite(leaf))
    return ok


def keep_if_finite(state, new_state, metrics: Dict[str, jax.Array], loss_limit: float):
    """The NaN guard: `-> (new_state, metrics)` if the update is finite, else `(state, metrics)`;
    the metrics gain `finite` (1.0 applied, 0.0 rejected)."""
    ok = update_is_finite(metrics, new_state.params, loss_limit)
    kept = jax.tree_util.tree_map(lambda new, old: jnp.where(ok, new, old), new_state, state)
    return kept, dict(metrics, **{FINITE_KEY: ok.astype(jnp.float32)})


class Trainer:
    """Builds every compiled piece of a run from one Config."""

    def __init__(self, config: Config):
        self.config = config
        self.variant = algorithms.get_variant(config.algo)
        self.env = envs.make(config.env, reward=self.variant.env_reward, **config.env_kwargs)
        env = self.env
        # each stage gets its own section of the config (and, as arguments, the few run keys it needs)
        self.ppo_settings = ppo.PPOSettings.of(config)
        self.source: algorithms.RewardSource = algorithms.make_reward_source(
            self.variant, env, reward_model.RewardModelSettings.of(config), config.gamma, config.share_params)
        if self.variant.advantage == "local" and not self.source.has_local:
            raise ConfigError(
                f"ALGO={config.algo} asks for local advantages but its reward source "
                f"{self.variant.reward_source!r} has no local rewards; use a global-advantage variant.")
        if self.variant.policy_loss not in ppo.POLICY_LOSSES:
            raise ConfigError(f"policy loss {self.variant.policy_loss!r} of ALGO={config.algo} is not registered.")
        if config.rm_warmup and not (self.source.uses_preferences and self.variant.policy_loss == "ppo"):
            raise ConfigError(
                f"RM_WARMUP={config.rm_warmup} holds PPO's advantages on the sparse reward until a reward "
                f"model has labels; ALGO={config.algo} has no preference-trained reward or no PPO loss; "
                f"set RM_WARMUP=0.")
        judge_settings = JudgeSettings.of(config)
        self.judge = (registry.get_judge(config.judge, env, judge_settings)
                      if self.source.uses_preferences else None)
        self.host_judge = bool(self.judge is not None and (self.judge.host or config.split_update))
        self.tape_len = config.tape_len or TAPE_EPISODES * env.episode_length
        if self.tape_len < env.episode_length + 1:
            raise ConfigError(f"TAPE_LEN={self.tape_len} cannot hold one episode of "
                              f"{env.episode_length} steps; set TAPE_LEN >= {2 * env.episode_length}.")
        self.buffer_episodes = config.buffer_episodes or 2 * config.num_envs
        self.prefs = preferences.PreferenceStage.of(preferences.PreferenceSettings.of(config),
                                                    self.source.uses_preferences, config.rollout_len,
                                                    self.tape_len, env.episode_length)
        net = networks.NetworkSettings.of(config)
        self.policy = networks.make_policy(env, net, config.share_params)
        self.critic = networks.Critic((net.hidden, net.hidden))
        self.rollout = make_rollout(env, self.policy, config.rollout_len, store_carry=net.rnn_chunk > 0)
        policy_loss = ppo.POLICY_LOSSES[self.variant.policy_loss]
        if self.variant.policy_loss in ppo.READS_Q_MINUS_V:   # Online-IPL's AWBC: its temperature
            policy_loss = functools.partial(policy_loss, beta=awbc.temperature(config.awbc_beta, config.beta))
        self.ppo_init, self.ppo_update = ppo.make_ppo_update(
            self.policy, self.critic, self.ppo_settings, config.batch_size, policy_loss)

    # -- init ----------------------------------------------------------------------------------
    def init(self, key) -> TrainState:
        key, key_actor, key_critic, key_rm, key_env = jax.random.split(key, 5)
        params = ppo.PPOParams(
            self.policy.init(key_actor),
            self.critic.init(key_critic, jnp.zeros((self.env.state_size,))),
        )
        num_envs = self.config.num_envs
        rollout = init_rollout_state(self.env, key_env, num_envs, self.tape_len, self.buffer_episodes,
                                     self.policy.initial_carry(num_envs))
        if self.config.stagger:
            rollout = warm_up(self.env, self.policy, params.actor, rollout, jax.random.fold_in(key_env, 1),
                              self.env.episode_length)
        return TrainState(params, self.ppo_init(params), ppo.value_norm_init(), self.source.init(key_rm),
                          rollout, key, jnp.zeros((), jnp.int32), self.prefs.init(rollout.tape, rollout.index))

    # -- collect: rollout + pair sampling --------------------------------------------------------
    def collect(self, state: TrainState):
        """`-> (state, traj [T, E], pairs [rm_steps, rm_pairs])`."""
        rollout, key, traj, pairs = self.collect_from(state.params.actor, state.rollout, state.key)
        return state._replace(rollout=rollout, key=key), traj, pairs

    def collect_from(self, actor_params, rollout: RolloutState, key):
        """The collect stage on only what it reads: `-> (rollout, key, traj, pairs)`. One compiled
        copy serves every variant that shares the env (their TrainStates differ elsewhere)."""
        key, key_roll, key_pairs = jax.random.split(key, 3)
        rollout, traj = self.rollout(actor_params, rollout, key_roll)
        return rollout, key, traj, self.prefs.draw(rollout, key_pairs)

    def label(self, state: TrainState, pairs):
        """In-jit labels `(p_a_better, valid)`, both `[rm_steps, rm_pairs]`."""
        if self.judge is None:
            return jnp.full(pairs.a.shape, 0.5), jnp.zeros(pairs.a.shape, bool)
        return preferences.label_pairs_in_jit(self.judge, state.rollout.index, pairs)

    # -- learn: reward model -> advantages -> PPO --------------------------------------------------
    def _update_reward_model(self, state: TrainState, train_pairs: preferences.TrainPairs, traj: Transition):
        """rm_steps rounds of the source's update, one per row of `train_pairs` (`[rm_steps,
        rm_pairs]`, from the preference stage: pairs of the tape or of P)."""
        if not self.source.uses_preferences:
            return state.rm_state, {}

        def step(rm_state, xs):
            a, b, p, ok, transitions = xs
            ep_a, ep_b, p = self.prefs.episodes(state.pref, state.rollout, a, b, p)
            return self.source.update_step(rm_state, ep_a, ep_b, p, ok, transitions)

        transitions = None
        if self.source.uses_transitions:   # the rollout [T, E] in rm_steps equal minibatches (remainder dropped)
            steps = self.config.rm_steps
            size = self.config.batch_size // steps
            split = lambda x: x.reshape((-1,) + x.shape[2:])[:steps * size].reshape((steps, size) + x.shape[2:])  # noqa: E731
            transitions = (split(traj.obs), split(traj.action), split(traj.global_state))
        xs = tuple(train_pairs) + (transitions,)
        rm_state, metrics = jax.lax.scan(step, state.rm_state, xs)
        return rm_state, jax.tree_util.tree_map(jnp.mean, metrics)

    def values(self, critic_params, value_norm: ppo.ValueNorm, global_state):
        """`global_state [T, E, S] -> (raw [T, E], value [T, E])`: the critic's output and its
        denormalised value in reward units."""
        raw = jax.vmap(jax.vmap(lambda s: self.critic.apply(critic_params, s)))(global_state)
        return raw, ppo.denormalize(value_norm, raw)

    def advantages(self, critic_params, value_norm: ppo.ValueNorm, traj: Transition,
                   rewards) -> Advantages:
        """The critic's values and the dual advantages (Eq. 9-10) of a rollout batch `[T, E]`
        under `rewards` (a `RewardOut`), with Proposition 4.2's checks where the source has
        mixer weights: both gaps are zero only when R = sum_i w_i r_i + c_t holds (c_t from the
        mixer bias alone; nonzero e.g. with MIXER=hyper)."""
        cfg = self.config
        raw_value, value = self.values(critic_params, value_norm, traj.global_state)
        _, next_value = self.values(critic_params, value_norm, traj.next_global_state)
        adv_tot, adv_local, returns = advantages.dual_advantages(
            rewards, value, next_value, traj.terminated, traj.truncated, cfg.gamma, cfg.gae_lambda,
            cfg.local_delta)
        checks = {}
        if rewards.weights is not None:
            reward_gap, adv_gap = advantages.prop42_gaps(rewards, adv_tot, adv_local, traj.terminated,
                                                         traj.truncated, cfg.gamma, cfg.gae_lambda)
            checks = {"adv/prop42_gap": jnp.mean(jnp.abs(adv_gap)),
                      "rm/decomp_gap": jnp.mean(jnp.abs(reward_gap))}
        return Advantages(raw_value, value, next_value, adv_tot, adv_local, returns, checks)

    def warmup_advantages(self, adv: Advantages, traj: Transition, ready: jax.Array) -> Advantages:
        """RM_WARMUP: `adv` once `ready` ([] bool: RM_WARMUP labelled pairs have trained the reward
        model, `PreferenceStage.count_labels`), before that the advantages of the env's own (sparse)
        reward `traj.reward` instead, A_tot for every actor's stream too. An untrained model's
        rewards are an arbitrary function of (o, a) (no labels move Q; only the V-step moves V) that
        normalised advantages amplify into a confident policy; with the rule judge and no wins every
        pair is a tie, so that can last (docs/trainer.md, "Before the first preference")."""
        cfg = self.config
        sparse_tot, _, sparse_returns = advantages.dual_advantages(   # the same critic values as `adv`
            algorithms.EnvRewardSource().rewards((), traj), adv.value, adv.next_value, traj.terminated,
            traj.truncated, cfg.gamma, cfg.gae_lambda, cfg.local_delta)
        pick = lambda model, env: jnp.where(ready, model, env)  # noqa: E731
        local = None if adv.adv_local is None else pick(adv.adv_local, sparse_tot[..., None])
        return adv._replace(adv_tot=pick(adv.adv_tot, sparse_tot), adv_local=local,
                            returns=pick(adv.returns, sparse_returns))

    def agent_advantages(self, adv: Advantages) -> jax.Array:
        """`[T, E, N]`: the stream each actor's PPO loss reads (before ADV_NORM): A^loc_i with a
        local-advantage variant (IMAP-LA), A_tot for every actor otherwise."""
        if self.variant.advantage == "local":
            return adv.adv_local
        return jnp.broadcast_to(adv.adv_tot[..., None], adv.adv_tot.shape + (self.env.num_agents,))

    def learn(self, state: TrainState, traj: Transition, pairs, p_a_better, valid):
        """`-> (state, metrics)`; labels from any judge (in jit or host). A non-finite update is
        not applied (the input state comes back) and reports `finite = 0`."""
        new_state, metrics = self._learn(state, traj, pairs, p_a_better, valid)
        return keep_if_finite(state, new_state, metrics, self.config.loss_limit)

    def _learn(self, state: TrainState, traj: Transition, pairs, p_a_better, valid):
        cfg = self.config
        valid = jnp.logical_and(valid, pairs.usable)
        pref, key, train_pairs, pref_metrics = self.prefs.add(state.pref, state.rollout, state.key, pairs,
                                                              p_a_better, valid)
        state = state._replace(pref=pref, key=key)
        rm_state, rm_metrics = self._update_reward_model(state, train_pairs, traj)
        rewards = self.source.rewards(rm_state, traj)

        adv = self.advantages(state.params.critic, state.value_norm, traj, rewards)
        # the pairs this iteration's reward-model steps were trained on count towards RM_WARMUP
        pref, ready, warmup_metrics = self.prefs.count_labels(pref, valid)
        if ready is not None:
            adv = self.warmup_advantages(adv, traj, ready)
        raw_value, returns = adv.raw_value, adv.returns
        raw_agents = self.agent_advantages(adv)
        adv_agents = ppo.apply_advantage_norm(raw_agents, self.ppo_settings.adv_norm)
        value_norm = self.ppo_settings.value_norm
        vn = ppo.value_norm_update(state.value_norm, returns) if value_norm else state.value_norm
        target = ppo.normalize(vn, returns)
        if not value_norm:
            raw_value = adv.value

        batch = ppo.PPOBatch(
            obs=traj.obs, avail=traj.avail, action=traj.action, log_prob=traj.log_prob,
            advantage=adv_agents, global_state=traj.global_state, value_old=raw_value,
            target=target, q_minus_v=self._q_minus_v(rewards),
        )
        if self.policy.recurrent:  # time-major [T, E] sequences, replayed from the start carry
            batch = batch._replace(first=traj.first, carry0=state.rollout.start_carry)
            if cfg.rnn_chunk:      # or [L, T/L * E] chunks, replayed from the carries stored at their starts
                batch = ppo.time_chunks(batch, traj.carry, cfg.rnn_chunk)
        else:
            batch = jax.tree_util.tree_map(lambda x: x.reshape((cfg.batch_size,) + x.shape[2:]), batch)
        key, key_ppo = jax.random.split(state.key)
        params, opt, ppo_metrics = self.ppo_update(state.params, state.opt, batch, key_ppo)
        metrics = dict(self._episode_metrics(traj), **rm_metrics, **ppo_metrics, **pref_metrics, **warmup_metrics,
                       **self._policy_metrics(state.params.actor, traj))
        metrics["adv/raw_std"] = jnp.std(raw_agents)   # before ADV_NORM
        metrics["critic/return_mean"] = jnp.mean(returns)
        metrics["train/reward_mean"] = jnp.mean(rewards.global_reward)
        metrics["train/reward_std"] = jnp.std(rewards.global_reward)
        if rewards.weights is not None:
            metrics["rm/w_mean"] = jnp.mean(rewards.weights)
            metrics["rm/w_min"] = jnp.min(rewards.weights)
            metrics.update(adv.checks)
        new_state = TrainState(params, opt, vn if value_norm else state.value_norm, rm_state,
                               state.rollout, key, state.iteration + 1, pref)
        return new_state, metrics

    def _q_minus_v(self, rewards) -> jax.Array:
        """`[T, E]` Q_tot - V_tot for the policy losses that read it (Online-IPL's AWBC), over the
        batch's std with AWBC_NORM; zeros otherwise, so that XLA drops the V_tot pass over the
        rollout that nothing else needs."""
        if self.variant.policy_loss in ppo.READS_Q_MINUS_V:
            if self.ppo_settings.awbc_norm:
                return awbc.normalize_q_minus_v(rewards.q_minus_v)
            return rewards.q_minus_v
        return jnp.zeros_like(rewards.global_reward)

    def _policy_metrics(self, actor_params, traj: Transition) -> Dict[str, jax.Array]:
        """Continuous actions on an env with control ranges (`env.action_low / action_high [N, A]`,
        which the env clips to): the rollout's sampled actions' mean |a| (`policy/action_abs`) and
        fraction of entries outside the range (`policy/action_sat`); for feed-forward actors also
        the deterministic action's (the Gaussian mean's, what evaluation plays) fraction outside
        (`policy/mean_sat`) and the mean std (`policy/std`). `{}` otherwise."""
        low = getattr(self.env, "action_low", None)
        if self.policy.discrete or low is None:
            return {}
        high, mask = self.env.action_high, self.policy.action_mask     # [N, A] each
        owned = jnp.sum(mask) * traj.action.shape[0] * traj.action.shape[1]
        outside = lambda a: jnp.sum(((a < low) | (a > high)) & mask) / owned  # noqa: E731
        out = {"policy/action_abs": jnp.sum(jnp.abs(traj.action) * mask) / owned,
               "policy/action_sat": outside(traj.action)}
        if not self.policy.recurrent:
            mean, log_std = jax.vmap(jax.vmap(lambda o: self.policy.gaussian_params(actor_params, o)))(traj.obs)
            out["policy/mean_sat"] = outside(mean)
            out["policy/std"] = jnp.sum(jnp.exp(log_std) * mask) / owned
        return out

    def _episode_metrics(self, traj: Transition) -> Dict[str, jax.Array]:
        done = traj.done.astype(jnp.float32)
        count = jnp.sum(done)
        mean_ret = jnp.sum(done * traj.episode_return) / jnp.maximum(count, 1.0)
        mean_len = jnp.sum(done * traj.episode_length) / jnp.maximum(count, 1.0)
        return {
            RETURN_KEY: jnp.where(count > 0, mean_ret, jnp.nan),
            "train/episode_length": jnp.where(count > 0, mean_len, jnp.nan),
            "train/episodes": count,
        }

    # -- whole iterations ------------------------------------------------------------------------
    def iteration(self, state: TrainState):
        """One guarded iteration, labels in jit: `-> (state, metrics)`."""
        state, traj, pairs = self.collect(state)
        p, valid = self.label(state, pairs)
        return self.learn(state, traj, pairs, p, valid)

    def chunk(self, state: TrainState, num_iterations: int):
        """`num_iterations` fused iterations: `-> (state, metrics [num_iterations])`."""
        return jax.lax.scan(lambda s, _: self.iteration(s), state, None, length=num_iterations)

    def train(self, key):
        """Pure: init + every iteration. `-> (final TrainState, metrics [num_iterations])`."""
        return self.chunk(self.init(key), self.config.num_iterations)


def make_train(config: Config):
    """`train(key) -> (TrainState, metrics)`, pure; `jax.jit(jax.vmap(make_train(c)))(keys)`."""
    return Trainer(config).train
