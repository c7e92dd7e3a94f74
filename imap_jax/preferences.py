"""Preferences: pairs of recent complete episodes, their labels, the preference buffer P, and the
preference stage that owns them inside an iteration.

    stage = PreferenceStage.of(PreferenceSettings.of(config), uses_preferences, rollout_len, tape_len,
                               episode_length)
    pref = stage.init(tape, index)                      # the stage's slot of the TrainState
    pairs = stage.draw(rollout, key)                    # collect: pairs [rm_steps, rm_pairs]
    p, valid = label_pairs_in_jit(judge, index, pairs)  # an in-jit judge, vmapped (a host judge
                                                        # labels the pairs `stage.to_label` marks)
    pref, key, train_pairs, metrics = stage.add(pref, rollout, key, pairs, p, valid)
    ep_a, ep_b, p = stage.episodes(pref, rollout, a, b, p)   # one reward-model step's episodes
    pref, ready, metrics = stage.count_labels(pref, valid)   # RM_WARMUP

The judges themselves (the interface, the label convention `p_a_better = P(first episode
preferred)`, rule / features / llm, the registry) are in `imap_jax/judges/`, TIES with them.

Settings: `PreferenceSettings` (RM_STEPS, RM_PAIRS, PREF_BUFFER, PREF_NEW, PREF_LABELS, RM_WARMUP).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, NamedTuple, Optional, Tuple

import jax
import jax.numpy as jnp

from imap_jax.judges.base import Judge
from imap_jax.keys import Section, need
from imap_jax.rollout import (
    EpisodeBatch, EpisodeIndex, EpisodeTape, RolloutState, gather_episodes, usable_episodes,
)


PREF_NEW = ("recent", "fresh")


@dataclass(frozen=True)
class PreferenceSettings(Section):
    """The preference stage's keys: pairs per iteration, buffer P, the labelling budget, warm-up."""

    rm_steps: int = 4           # reward-model steps per iteration, each on RM_PAIRS labelled pairs
    rm_pairs: int = 8
    pref_buffer: int = 0        # preference buffer P capacity in pairs (Algorithm 1); 0 = fresh pairs only
    #                             (0 by default: P trained worse in a short check, docs/trainer.md)
    pref_new: str = "recent"    # P's new pairs: recent (any two usable episodes, as without P) | fresh (one of this rollout)
    pref_labels: int = 0        # new pairs labelled per iteration, at most (the first usable ones); 0 = all RM_STEPS*RM_PAIRS
    rm_warmup: int = 0          # PPO reads the env's sparse reward until the reward model has been trained
    #                             on this many labelled pairs (per seed); 0 = off, Algorithm 1 as written
    #                             (not in the paper; docs/trainer.md, "Before the first preference")

    def check(self) -> None:
        for key in ("rm_steps", "rm_pairs"):
            need(getattr(self, key) >= 1, f"{key.upper()}={getattr(self, key)} must be at least 1.")
        need(self.rm_warmup >= 0, f"RM_WARMUP={self.rm_warmup} must be >= 0 (0 = off).")
        need(self.pref_new in PREF_NEW, f"PREF_NEW={self.pref_new} is unknown; choose recent or fresh.")
        new_pairs = self.rm_steps * self.rm_pairs
        need(self.pref_buffer >= 0, f"PREF_BUFFER={self.pref_buffer} must be >= 0 (0 = off).")
        need(0 <= self.pref_labels <= new_pairs,
             f"PREF_LABELS={self.pref_labels} must be between 0 (every drawn pair) and the "
             f"RM_STEPS*RM_PAIRS={new_pairs} pairs drawn per iteration.")
        need(self.pref_buffer == 0 or self.pref_buffer >= new_pairs,
             f"PREF_BUFFER={self.pref_buffer} is smaller than the RM_STEPS*RM_PAIRS={new_pairs} pairs "
             f"labelled per iteration; set PREF_BUFFER=0 (off) or at least {new_pairs}.")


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


# -- the preference stage: which pairs are drawn, what the reward model trains on, when its
#    rewards are trusted (PREF_BUFFER, PREF_NEW, RM_WARMUP) ------------------------------------------

class PrefState(NamedTuple):
    """The preference stage's slot of the TrainState; a field is `()` (no leaves) when its option is off."""

    buffer: Any = ()     # PrefBuffer with PREF_BUFFER > 0
    labelled: Any = ()   # [] float32 labelled pairs the reward model has been trained on, RM_WARMUP > 0


class TrainPairs(NamedTuple):
    """What the reward model's `rm_steps` rounds iterate over, each `[rm_steps, rm_pairs]`: slots
    of the episode index (tape pairs) or of P (then `a == b`, the label is read from P)."""

    a: jax.Array
    b: jax.Array
    p_a_better: jax.Array
    valid: jax.Array


class PreferenceStage:
    """Pairs for the reward model, P and the warm-up count, from the preference settings alone.

    `buffer` (PREF_BUFFER, 0 = off: each iteration trains on its own fresh pairs of the tape),
    `new_pairs` (PREF_NEW: `recent` any two usable episodes; `fresh` the first of each pair from
    this rollout, so no pair is labelled twice), `labels` (PREF_LABELS: at most this many of the
    drawn pairs are labelled per iteration, the first usable ones; 0 = every drawn pair: the
    labelling budget of a slow judge), `warmup` (RM_WARMUP labelled pairs before the reward
    model's advantages are used, 0 = off). A stage of a variant without preferences holds
    nothing. Pure: every method is jit-able and reads only its arguments."""

    def __init__(self, *, rm_steps: int, rm_pairs: int, rollout_len: int, tape_len: int,
                 episode_length: int, buffer: int = 0, new_pairs: str = "recent", labels: int = 0,
                 warmup: int = 0, uses_preferences: bool = True):
        self.shape = (rm_steps, rm_pairs)
        self.rollout_len, self.tape_len, self.episode_length = rollout_len, tape_len, episode_length
        self.buffer = buffer if uses_preferences else 0
        self.fresh = bool(self.buffer) and new_pairs == "fresh"
        self.labels = labels if uses_preferences else 0
        self.warmup = warmup if uses_preferences else 0

    @classmethod
    def of(cls, settings: PreferenceSettings, uses_preferences: bool, rollout_len: int, tape_len: int,
           episode_length: int) -> "PreferenceStage":
        """The stage of a run: its `PreferenceSettings`, whether its variant uses preferences, the
        rollout's length (ROLLOUT_LEN), the tape's, and the env's episode length."""
        return cls(rm_steps=settings.rm_steps, rm_pairs=settings.rm_pairs, rollout_len=rollout_len,
                   tape_len=tape_len, episode_length=episode_length, buffer=settings.pref_buffer,
                   new_pairs=settings.pref_new, labels=settings.pref_labels, warmup=settings.rm_warmup,
                   uses_preferences=uses_preferences)

    def init(self, tape: EpisodeTape, index: EpisodeIndex) -> PrefState:
        """An empty P (when on) and a zero warm-up count (when on)."""
        buffer = pref_buffer_init(tape, index, self.buffer, self.episode_length) if self.buffer else ()
        return PrefState(buffer, jnp.zeros((), jnp.float32) if self.warmup else ())

    def draw(self, rollout: RolloutState, key: jax.Array) -> PairSample:
        """This iteration's new pairs `[rm_steps, rm_pairs]` of the tape (after the rollout); with
        PREF_LABELS only the first `labels` usable ones (row-major) stay usable."""
        fresh_after = rollout.counter - self.rollout_len if self.fresh else None
        pairs = sample_pairs(rollout.index, rollout.counter, self.tape_len, key, self.shape, fresh_after)
        if self.labels:
            flat = pairs.usable.reshape(-1)
            kept = flat & (jnp.cumsum(flat.astype(jnp.int32)) <= self.labels)
            pairs = pairs._replace(usable=kept.reshape(pairs.usable.shape))
        return pairs

    def to_label(self, pairs: PairSample) -> Optional[jax.Array]:
        """Which pairs a host judge is asked about: with P (each pair is kept, so each is labelled
        once) or a PREF_LABELS budget only the usable ones; `None` = every pair (the labels of
        unusable ones are masked)."""
        return pairs.usable if self.buffer or self.labels else None

    def add(self, pref: PrefState, rollout: RolloutState, key: jax.Array, pairs: PairSample,
            p_a_better: jax.Array, valid: jax.Array):
        """Take this iteration's labels: `-> (pref, key, TrainPairs, metrics)`. Without P the reward
        model trains on the labelled pairs themselves; with P (Algorithm 1, lines 5-14) they are
        appended (episodes copied off the tape), the key advances, and the reward model trains on
        pairs sampled uniformly from P."""
        if not self.buffer:
            return pref, key, TrainPairs(pairs.a, pairs.b, p_a_better, valid), {}
        flat = lambda x: x.reshape(-1)  # noqa: E731
        ep_a = gather_episodes(rollout.tape, rollout.index, flat(pairs.a), self.episode_length)
        ep_b = gather_episodes(rollout.tape, rollout.index, flat(pairs.b), self.episode_length)
        buffer = pref_buffer_add(pref.buffer, ep_a, ep_b, flat(p_a_better), flat(valid))
        key = jax.random.fold_in(key, 1)
        slots, ok = pref_buffer_sample(buffer, jax.random.fold_in(key, 2), pairs.a.shape)
        metrics = {"pref/added": jnp.sum(valid).astype(jnp.float32),
                   "pref/buffer_pairs": buffer.count.astype(jnp.float32)}
        return pref._replace(buffer=buffer), key, TrainPairs(slots, slots, p_a_better, ok), metrics

    def episodes(self, pref: PrefState, rollout: RolloutState, a, b, p_a_better):
        """One reward-model round's pairs as episodes: `a, b [P]` from `TrainPairs` ->
        `(ep_a, ep_b [P, L, ...], p_a_better [P])`, from P or from the tape."""
        if self.buffer:
            return pref_buffer_take(pref.buffer, a)
        return (gather_episodes(rollout.tape, rollout.index, a, self.episode_length),
                gather_episodes(rollout.tape, rollout.index, b, self.episode_length), p_a_better)

    def count_labels(self, pref: PrefState, valid: jax.Array):
        """RM_WARMUP: add this iteration's labelled pairs to the count: `-> (pref, ready, metrics)`,
        `ready` `[]` bool once the count reaches RM_WARMUP (`None` when the warm-up is off)."""
        if not self.warmup:
            return pref, None, {}
        labelled = pref.labelled + jnp.sum(valid).astype(jnp.float32)
        ready = labelled >= self.warmup
        return (pref._replace(labelled=labelled), ready,
                {"rm/labelled": labelled, "rm/ready": ready.astype(jnp.float32)})
