"""Rollout: `lax.scan` over T steps of `E` vmapped envs under the decentralised policy, and the
ring buffer of recent complete episodes that the preference learner samples from.

The episode buffer has two parts, both fixed-size arrays inside the jitted state:

- `EpisodeTape`: every env's last `H` steps, time-major `[H, E, ...]`. All envs step in lock
  step, so step `c` of the run is written at row `c % H` with one `dynamic_update_slice` per
  field (cheap, unlike copying whole episodes every step). This is the per-env episode assembly
  area, indexed by run step.
- `EpisodeIndex`: a ring of the last `B` completed episodes: which env, at which run step it
  started, its length, its sparse return (sum of env rewards), dense return and features. An
  entry is written when the episode's `done` arrives; it stays usable while its first step is
  still on the tape (`start >= counter - H`), which holds for every episode that ended within
  the last `H - episode_length` steps.

`gather_episodes` copies chosen episodes out of the tape into `[P, L, ...]` arrays padded to the
env's `episode_length` with a validity mask.

Recurrent actors (`policy.recurrent`, ACTOR=gru): the agents' hidden state `[E, N, H]` lives in
`RolloutState.actor_carry` (so it is checkpointed and carries over between iterations) and is
reset to zeros at every episode's first step (`Transition.first`). The rollout also keeps the
hidden state it started from in `RolloutState.start_carry`: with `first`, that is all PPO needs
to replay the `[T]` sequences and recompute the collection log-probs exactly. For the MLP
policy both are `()` (no leaves).
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from envs.core import ACTION_BOUND  # continuous actions are clipped to [-1, 1] before env.step


class Transition(NamedTuple):
    """One env step of all agents. Shapes for one env; the rollout returns `[T, E, ...]`."""

    obs: jax.Array                # [N, O] o_t
    global_state: jax.Array       # [S]    s_t
    avail: jax.Array              # [N, K] avail actions at o_t (all True for continuous)
    action: jax.Array             # [N, A] float (continuous, unclipped) | [N] int32 (discrete)
    log_prob: jax.Array           # [N]    log pi_i(a_i | o_i) at collection time
    reward: jax.Array             # []     env reward (sparse or dense, per the env's option)
    terminated: jax.Array         # []     bool: s_{t+1} terminal, no bootstrapping
    truncated: jax.Array          # []     bool: time limit, bootstrap from next_obs
    next_obs: jax.Array           # [N, O] o_{t+1} reached by this step (before auto-reset)
    next_global_state: jax.Array  # [S]    s_{t+1} likewise
    episode_return: jax.Array     # []     dense return of the episode so far (final when done)
    episode_length: jax.Array     # []     int
    first: Any = ()               # []     bool: o_t is an episode's first (recurrent actor; () for MLP)
    carry: Any = ()               # [N, H] the actor's hidden state entering step t, before the reset
                                  #        at `first`; only when the rollout stores it (RNN_CHUNK > 0)

    @property
    def done(self) -> jax.Array:
        return jnp.logical_or(self.terminated, self.truncated)


class EpisodeTape(NamedTuple):
    """Last H steps of every env, time-major."""

    obs: jax.Array                # [H, E, N, O]
    action: jax.Array             # [H, E, N, A] | [H, E, N]
    next_obs: jax.Array           # [H, E, N, O]
    global_state: jax.Array       # [H, E, S]
    next_global_state: jax.Array  # [H, E, S]
    terminated: jax.Array         # [H, E] bool


class EpisodeIndex(NamedTuple):
    """Ring of the last B completed episodes (metadata; the steps live on the tape)."""

    env: jax.Array           # [B] int32 which env
    start: jax.Array         # [B] int32 run step of the episode's first step
    length: jax.Array        # [B] int32
    sparse_return: jax.Array  # [B] sum of env rewards over the episode
    dense_return: jax.Array  # [B] the env's dense episode return (metrics)
    features: jax.Array      # [B, F]
    filled: jax.Array        # [B] bool
    ptr: jax.Array           # [] int32 next slot


class RolloutState(NamedTuple):
    """What the rollout carries between iterations."""

    env_state: object        # EnvState with a leading [E] axis
    tape: EpisodeTape
    index: EpisodeIndex
    counter: jax.Array       # [] int32 run steps taken so far (the next tape row is counter % H)
    ep_start: jax.Array      # [E] int32 run step at which each env's current episode started
    ep_reward: jax.Array     # [E] sum of env rewards of each env's current episode
    actor_carry: Any = ()    # [E, N, H] recurrent actor's hidden state now; () for the MLP actor
    start_carry: Any = ()    # [E, N, H] its value when the last rollout started; () for MLP


class EpisodeBatch(NamedTuple):
    """Episodes copied out of the tape, padded to L = episode_length."""

    obs: jax.Array                # [P, L, N, O]
    action: jax.Array             # [P, L, N, A] | [P, L, N]
    next_obs: jax.Array           # [P, L, N, O]
    global_state: jax.Array       # [P, L, S]
    next_global_state: jax.Array  # [P, L, S]
    terminated: jax.Array         # [P, L] bool
    mask: jax.Array               # [P, L] bool: step exists
    sparse_return: jax.Array      # [P]
    features: jax.Array           # [P, F]


def init_rollout_state(env, key, num_envs: int, tape_len: int, buffer_episodes: int,
                       actor_carry: Any = ()) -> RolloutState:
    """Reset `num_envs` envs and allocate an empty tape and index; `actor_carry` is the recurrent
    policy's `initial_carry(num_envs)` (`()` for the MLP policy)."""
    env_state = jax.vmap(env.reset)(jax.random.split(key, num_envs))
    h, e, n = tape_len, num_envs, env.num_agents
    act_shape = (h, e, n) if env.discrete else (h, e, n, env.action_size)
    act_dtype = jnp.int32 if env.discrete else jnp.float32
    tape = EpisodeTape(
        obs=jnp.zeros((h, e, n, env.obs_size)),
        action=jnp.zeros(act_shape, act_dtype),
        next_obs=jnp.zeros((h, e, n, env.obs_size)),
        global_state=jnp.zeros((h, e, env.state_size)),
        next_global_state=jnp.zeros((h, e, env.state_size)),
        terminated=jnp.zeros((h, e), bool),
    )
    b = buffer_episodes
    index = EpisodeIndex(
        env=jnp.zeros((b,), jnp.int32), start=jnp.zeros((b,), jnp.int32),
        length=jnp.zeros((b,), jnp.int32), sparse_return=jnp.zeros((b,)),
        dense_return=jnp.zeros((b,)), features=jnp.zeros((b, env.num_features)),
        filled=jnp.zeros((b,), bool), ptr=jnp.zeros((), jnp.int32),
    )
    zeros_e = jnp.zeros((num_envs,), jnp.int32)
    return RolloutState(env_state, tape, index, jnp.zeros((), jnp.int32), zeros_e,
                        jnp.zeros((num_envs,)), actor_carry, actor_carry)


def warm_up(env, policy, actor_params, rollout_state: RolloutState, key, max_steps: int) -> RolloutState:
    """STAGGER: step env e `k_e ~ U{0, ..., max_steps - 1}` times under the initial policy, unrecorded,
    so the envs' episodes end at different phases (the env's own step counters run on, so each
    episode still ends at the env's limit).

    An env that took warm-up steps starts with a partial episode whose first steps are not on the
    tape: its `ep_start` is set below `-tape_len`, so that episode never counts as usable and is
    never paired (its env-side metrics, return and length, are those of the whole episode).
    Costs `max_steps` vmapped env steps, once."""
    num_envs = rollout_state.ep_start.shape[0]
    key_k, key_steps = jax.random.split(key)
    k = jax.random.randint(key_k, (num_envs,), 0, max_steps)
    carry0 = policy.initial_carry(num_envs)
    first = jnp.ones((num_envs,), bool)

    def step(es, xs):
        i, key_t = xs
        _, action, _ = jax.vmap(policy.sample_step, in_axes=(None, 0, 0, 0, 0, 0))(
            actor_params, carry0, es.obs, es.avail_actions, first, jax.random.split(key_t, num_envs))
        env_action = action if env.discrete else jnp.clip(action, -ACTION_BOUND, ACTION_BOUND)
        ns = jax.vmap(env.step)(es, env_action)
        take = i < k
        return jax.tree_util.tree_map(
            lambda new, old: jnp.where(take.reshape(take.shape + (1,) * (new.ndim - 1)), new, old), ns, es), None

    env_state, _ = jax.lax.scan(step, rollout_state.env_state,
                                (jnp.arange(max_steps), jax.random.split(key_steps, max_steps)))
    tape_len = rollout_state.tape.terminated.shape[0]
    ep_start = jnp.where(k > 0, -(tape_len + 1), rollout_state.ep_start).astype(jnp.int32)
    return rollout_state._replace(env_state=env_state, ep_start=ep_start)


def _write_tape(tape: EpisodeTape, row: jax.Array, tr: Transition) -> EpisodeTape:
    """Write one step of every env (`tr` fields `[E, ...]`) at tape row `row`."""
    put = lambda buf, x: jax.lax.dynamic_update_index_in_dim(buf, x.astype(buf.dtype), row, 0)  # noqa: E731
    return EpisodeTape(
        obs=put(tape.obs, tr.obs), action=put(tape.action, tr.action),
        next_obs=put(tape.next_obs, tr.next_obs), global_state=put(tape.global_state, tr.global_state),
        next_global_state=put(tape.next_global_state, tr.next_global_state),
        terminated=put(tape.terminated, tr.terminated),
    )


def _write_index(index: EpisodeIndex, done, env_ids, start, length, sparse_ret, dense_ret, features):
    """Append the episodes that ended this step (`done [E]`) to the ring; others are dropped."""
    capacity = index.filled.shape[0]
    order = jnp.cumsum(done.astype(jnp.int32)) - 1
    slot = jnp.where(done, (index.ptr + order) % capacity, capacity)  # capacity = out of range
    put = lambda buf, x: buf.at[slot].set(x.astype(buf.dtype), mode="drop")  # noqa: E731
    return EpisodeIndex(
        env=put(index.env, env_ids), start=put(index.start, start), length=put(index.length, length),
        sparse_return=put(index.sparse_return, sparse_ret), dense_return=put(index.dense_return, dense_ret),
        features=put(index.features, features), filled=put(index.filled, done),
        ptr=(index.ptr + jnp.sum(done.astype(jnp.int32))) % capacity,
    )


def make_rollout(env, policy, num_steps: int, store_carry: bool = False):
    """Build `rollout(actor_params, rollout_state, key) -> (rollout_state, Transition [T, E, ...])`.

    A recurrent policy steps its hidden state `rollout_state.actor_carry` (reset where `first`);
    the returned state's `start_carry` is the hidden state this rollout started from. With
    `store_carry` (recurrent only) every step's entering hidden state is kept in `Transition.carry`
    (`[T, E, N, H]`, what PPO's RNN_CHUNK replay starts its chunks from); without it the field is
    `()`, so a trajectory that leaves the jit (the host-judge path) does not carry it."""
    keep_carry = bool(store_carry and policy.recurrent)

    def step(carry, key_t):
        actor_params, rs = carry
        es = rs.env_state
        num_envs = rs.ep_start.shape[0]
        keys = jax.random.split(key_t, num_envs)
        first = rs.ep_start == rs.counter
        actor_carry, action, log_prob = jax.vmap(policy.sample_step, in_axes=(None, 0, 0, 0, 0, 0))(
            actor_params, rs.actor_carry, es.obs, es.avail_actions, first, keys)
        env_action = action if env.discrete else jnp.clip(action, -ACTION_BOUND, ACTION_BOUND)
        ns = jax.vmap(env.step)(es, env_action)
        tr = Transition(
            obs=es.obs, global_state=es.global_state, avail=es.avail_actions, action=action,
            log_prob=log_prob, reward=ns.reward, terminated=ns.terminated, truncated=ns.truncated,
            next_obs=ns.final_obs, next_global_state=ns.final_global_state,
            episode_return=ns.metrics["episode_return"], episode_length=ns.metrics["episode_length"],
            first=first if policy.recurrent else (),
            carry=rs.actor_carry if keep_carry else (),
        )
        done = tr.done
        tape_len = rs.tape.terminated.shape[0]
        tape = _write_tape(rs.tape, rs.counter % tape_len, tr)
        ep_reward = rs.ep_reward + ns.reward
        index = _write_index(
            rs.index, done, jnp.arange(num_envs), rs.ep_start, rs.counter - rs.ep_start + 1,
            ep_reward, ns.metrics["episode_return"], ns.features,
        )
        next_counter = rs.counter + 1
        rs = RolloutState(
            env_state=ns, tape=tape, index=index, counter=next_counter,
            ep_start=jnp.where(done, next_counter, rs.ep_start),
            ep_reward=jnp.where(done, 0.0, ep_reward),
            actor_carry=actor_carry, start_carry=rs.start_carry,
        )
        return (actor_params, rs), tr

    def rollout(actor_params, rollout_state, key):
        rollout_state = rollout_state._replace(start_carry=rollout_state.actor_carry)
        (_, rollout_state), traj = jax.lax.scan(
            step, (actor_params, rollout_state), jax.random.split(key, num_steps))
        return rollout_state, traj

    return rollout


def usable_episodes(index: EpisodeIndex, counter: jax.Array, tape_len: int) -> jax.Array:
    """`[B]` bool: the entry is filled and its first step is still on the tape."""
    return jnp.logical_and(index.filled, index.start >= counter - tape_len)


def gather_episodes(tape: EpisodeTape, index: EpisodeIndex, ids: jax.Array, max_len: int) -> EpisodeBatch:
    """Copy the episodes `ids [P]` (index slots) off the tape, padded to `max_len` steps."""
    tape_len = tape.terminated.shape[0]
    t = jnp.arange(max_len)
    rows = (index.start[ids][:, None] + t[None, :]) % tape_len      # [P, L]
    cols = jnp.broadcast_to(index.env[ids][:, None], rows.shape)    # [P, L]
    mask = t[None, :] < index.length[ids][:, None]
    take = lambda buf: buf[rows, cols]  # noqa: E731
    return EpisodeBatch(
        obs=take(tape.obs), action=take(tape.action), next_obs=take(tape.next_obs),
        global_state=take(tape.global_state), next_global_state=take(tape.next_global_state),
        terminated=jnp.logical_and(take(tape.terminated), mask), mask=mask,
        sparse_return=index.sparse_return[ids], features=index.features[ids],
    )
