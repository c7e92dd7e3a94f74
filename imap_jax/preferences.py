"""Preferences: pairs of recent complete episodes, their labels, and the preference buffer P.

    pairs = sample_pairs(index, counter, tape_len, key, (rm_steps, rm_pairs))
    p, valid = label_pairs_in_jit(judge, index, pairs)          # an in-jit judge, vmapped
    feats_a, feats_b, ret_a, ret_b = pair_inputs(index, pairs)  # what a host judge sees

The judges themselves (the interface, the label convention `p_a_better = P(first episode
preferred)`, rule / features / llm, the registry) are in `imap_jax/judges/`.
"""
from __future__ import annotations

from typing import NamedTuple, Tuple

import jax
import jax.numpy as jnp

from imap_jax.judges.base import Judge
from imap_jax.rollout import EpisodeBatch, EpisodeIndex, EpisodeTape, gather_episodes, usable_episodes


class PairSample(NamedTuple):
    """Pairs drawn from the episode index (slots into `EpisodeIndex`)."""

    a: jax.Array       # [...] int32 slot of the first episode
    b: jax.Array       # [...] int32 slot of the second episode
    usable: jax.Array  # [...] bool: both slots hold usable, distinct episodes


def sample_pairs(index: EpisodeIndex, counter: jax.Array, tape_len: int, key: jax.Array,
                 shape: Tuple[int, ...], fresh_after=None) -> PairSample:
    """Uniform pairs of distinct usable episodes; `usable` is False while fewer than 2 exist.

    `fresh_after` (a run step, optional): the first episode of each pair must have ended at or
    after it (an episode of this iteration's rollout), so no pair is drawn twice across
    iterations for the preference buffer; the second is any other usable episode."""
    ok = usable_episodes(index, counter, tape_len)
    ok_a = ok if fresh_after is None else ok & (index.start + index.length - 1 >= fresh_after)
    logits = jnp.where(ok_a, 0.0, -jnp.inf)
    safe = jnp.where(jnp.any(ok_a), logits, 0.0)
    key_a, key_b = jax.random.split(key)
    a = jax.random.categorical(key_a, safe, shape=shape)
    slots = jnp.arange(ok.shape[0])
    logits_b = jnp.where(slots[None, :] == a.reshape(-1, 1), -jnp.inf, safe[None, :])
    logits_b = jnp.where(jnp.all(jnp.isinf(logits_b), axis=-1, keepdims=True), 0.0, logits_b)
    keys_b = jax.random.split(key_b, a.size)
    b = jax.vmap(jax.random.categorical)(keys_b, logits_b).reshape(shape)
    usable = jnp.logical_and(jnp.sum(ok) >= 2, jnp.logical_and(ok_a[a], ok[b]))
    usable = jnp.logical_and(usable, a != b)
    return PairSample(a.astype(jnp.int32), b.astype(jnp.int32), usable)


def label_pairs_in_jit(judge: Judge, index: EpisodeIndex, pairs: PairSample):
    """Labels of every pair with an in-jit judge. `-> (p_a_better [...], valid [...])`."""
    flat_a, flat_b = pairs.a.reshape(-1), pairs.b.reshape(-1)
    p, valid = jax.vmap(judge.fn)(index.features[flat_a], index.features[flat_b],
                                  index.sparse_return[flat_a], index.sparse_return[flat_b])
    p, valid = p.reshape(pairs.a.shape), valid.reshape(pairs.a.shape)
    return p, jnp.logical_and(valid, pairs.usable)


def pair_inputs(index: EpisodeIndex, pairs: PairSample):
    """What a host judge sees: `(features_a, features_b, return_a, return_b)` with the pair shape."""
    return (index.features[pairs.a], index.features[pairs.b],
            index.sparse_return[pairs.a], index.sparse_return[pairs.b])


# -- the preference buffer P (Algorithm 1, lines 2, 5-14) ------------------------------------------

class PrefBuffer(NamedTuple):
    """FIFO of labelled pairs, each with a copy of its two episodes (`C` = PREF_BUFFER pairs).

    The episodes are copied in because the tape they come from is overwritten after about one
    episode length; a pair then stays usable for as long as it is in P. Slots `[0, count)` hold
    pairs (filled in order, then overwritten oldest first from `ptr`). Episodes are stored compact:
    `obs [C, L + 1, N, O]` and `global_state [C, L + 1, S]` hold o_0, o_1, ..., o_L (the env
    contract makes `next_obs_t == obs_{t+1}` inside an episode), `next_obs` and
    `next_global_state` are `()`; `pref_buffer_take` rebuilds full `EpisodeBatch`es."""

    a: EpisodeBatch        # [C, L, ...] first episode of each pair (compact)
    b: EpisodeBatch        # [C, L, ...] second episode (compact)
    p_a_better: jax.Array  # [C] its label (from the judge, once)
    count: jax.Array       # [] int32 pairs held (<= C)
    ptr: jax.Array         # [] int32 next slot to write


def compact_episodes(ep: EpisodeBatch) -> EpisodeBatch:
    """`[K, L, ...]` -> the compact form: `obs`, `global_state` get `L + 1` rows (o_0 then every
    reached o_{t+1}); `next_obs`, `next_global_state` become `()`."""
    ext = lambda first, reached: jnp.concatenate([first[:, :1], reached], axis=1)  # noqa: E731
    return ep._replace(obs=ext(ep.obs, ep.next_obs), global_state=ext(ep.global_state, ep.next_global_state),
                       next_obs=(), next_global_state=())


def expand_episodes(ep: EpisodeBatch) -> EpisodeBatch:
    """Inverse of `compact_episodes` on every valid step (`obs_t = next_obs_{t-1}` within an episode)."""
    return ep._replace(obs=ep.obs[:, :-1], next_obs=ep.obs[:, 1:],
                       global_state=ep.global_state[:, :-1], next_global_state=ep.global_state[:, 1:])


def pref_buffer_init(tape: EpisodeTape, index: EpisodeIndex, capacity: int, max_len: int) -> PrefBuffer:
    """An empty P whose episode arrays have the tape's field shapes (compact, `[C, max_len (+1), ...]`)."""
    empty = compact_episodes(gather_episodes(tape, index, jnp.zeros((capacity,), jnp.int32), max_len))
    empty = jax.tree_util.tree_map(jnp.zeros_like, empty)
    zero = jnp.zeros((), jnp.int32)
    return PrefBuffer(empty, empty, jnp.zeros((capacity,)), zero, zero)


def pref_buffer_add(buf: PrefBuffer, ep_a: EpisodeBatch, ep_b: EpisodeBatch, p_a_better, valid) -> PrefBuffer:
    """Append the valid pairs of `[K]` (full `EpisodeBatch`es, order kept) FIFO; `K <= C` (Config checks it)."""
    capacity = buf.p_a_better.shape[0]
    order = jnp.cumsum(valid.astype(jnp.int32)) - 1
    slot = jnp.where(valid, (buf.ptr + order) % capacity, capacity)   # capacity = dropped
    put = lambda store, x: store.at[slot].set(x.astype(store.dtype), mode="drop")  # noqa: E731
    added = jnp.sum(valid.astype(jnp.int32))
    return PrefBuffer(jax.tree_util.tree_map(put, buf.a, compact_episodes(ep_a)),
                      jax.tree_util.tree_map(put, buf.b, compact_episodes(ep_b)),
                      put(buf.p_a_better, p_a_better), jnp.minimum(buf.count + added, capacity),
                      (buf.ptr + added) % capacity)


def pref_buffer_sample(buf: PrefBuffer, key: jax.Array, shape: Tuple[int, ...]):
    """Uniform slots with replacement among the held pairs: `-> (slots [shape], valid [shape])`
    (valid is False while P is empty)."""
    slots = jax.random.randint(key, shape, 0, jnp.maximum(buf.count, 1))
    return slots.astype(jnp.int32), jnp.broadcast_to(buf.count > 0, shape)


def pref_buffer_take(buf: PrefBuffer, slots: jax.Array):
    """`(ep_a, ep_b, p_a_better)` of the pairs at `slots [P]`, as full `EpisodeBatch`es `[P, L, ...]`."""
    take = lambda x: x[slots]  # noqa: E731
    return (expand_episodes(jax.tree_util.tree_map(take, buf.a)),
            expand_episodes(jax.tree_util.tree_map(take, buf.b)), buf.p_a_better[slots])
