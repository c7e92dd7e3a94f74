"""Every registered variant, a few jitted iterations on real tasks, with one compiled rollout per task.

Shared by test_variants_mamujoco.py, test_variants_mamujoco_more.py and test_variants_combat.py
(separate files so that pytest-xdist's `--dist loadfile` spreads them over its workers; the
folder sorts first so that these, the longest files, start first instead of ending the run on
one worker).

Compiling the env step dominates (MJX: ~15 s per rollout on 2 cores; the learning update of one
variant: a few seconds), so the rollout is compiled once per task and env reward mode
(`Trainer.collect_from` reads only the actor parameters, the rollout state and the key, which every
variant of a task shares), and each variant compiles only its own `label` and `learn`. An
iteration is exactly `Trainer.iteration`: collect -> label -> learn.
"""
from __future__ import annotations

import jax
import numpy as np

from fast_compile import compile_fast
from imap_jax import algorithms
from imap_jax.config import parse_overrides
from imap_jax.train import Trainer

TINY = ["NUM_ENVS=2", "ROLLOUT_LEN=8", "MINIBATCH_SIZE=8", "EPOCHS=2", "HIDDEN=8", "RM_HIDDEN=8",
        "RM_STEPS=2", "RM_PAIRS=2", "ENV_EPISODE_LENGTH=4", "TOTAL_STEPS=32"]
ITERS = 2
MAMUJOCO_TASKS = ["halfcheetah_2x3", "hopper_3x1"]                   # test_variants_mamujoco.py
MAMUJOCO_MORE = ["halfcheetah_6x1", "swimmer_2x1", "reacher_2x1"]     # test_variants_mamujoco_more.py
COMBAT_SCENARIOS = ["protoss_5_vs_5", "terran_10_vs_10", "zerg_10_vs_11"]   # test_variants_combat.py
FAMILY_TASKS = {"mamujoco": MAMUJOCO_TASKS + MAMUJOCO_MORE, "combat": COMBAT_SCENARIOS}
# The first task of each family runs every variant, the dense-reward ones included (they need a
# second compiled rollout per task, the most expensive program here: dense_mappo, the upper bound
# that is not one of the paper's methods, runs there only). Every other task runs IMAP and a share
# of the other sparse-reward variants, dealt round-robin, so that every sparse variant trains on at
# least two tasks of each family and every task on at least two variants: a variant's update
# depends on the task only through its shapes (agents, observation and action sizes, discrete or
# continuous), and each variant's own learn step is the one compile per (task, variant) that counts.
DENSE_REWARD_TASKS = tuple(tasks[0] for tasks in FAMILY_TASKS.values())   # halfcheetah_2x3, protoss_5_vs_5
ON_EVERY_TASK = "imap"


def _dealt_variants():
    """The variants `variants_for` deals over a family's tasks (all but the dense-reward ones)."""
    return [n for n, v in algorithms.VARIANTS.items() if v.env_reward != "dense"]


def variants_for(env_name: str):
    """The registered variants that train on `env_name` (the deal above; unknown tasks: every
    sparse-reward variant)."""
    if env_name in DENSE_REWARD_TASKS:
        return list(algorithms.VARIANTS)
    sparse = _dealt_variants()
    tasks = next((t for t in FAMILY_TASKS.values() if env_name in t), None)
    if tasks is None:
        return sparse
    others, rest = tasks[1:], [n for n in sparse if n != ON_EVERY_TASK]
    dealt = [n for i, n in enumerate(rest) if others[i % len(others)] == env_name]
    return [ON_EVERY_TASK] + dealt


def check_coverage(tasks):
    """The deal of `variants_for` over one family's `tasks`: every variant on the first, every
    sparse-reward variant on >= 2, IMAP on all, >= 2 variants on each, dense-reward ones on the first only."""
    assert set(variants_for(tasks[0])) == set(algorithms.VARIANTS)
    sparse = _dealt_variants()
    assert {"imap", "imap_ga", "sparse_mappo", "sl_mappo", "online_ipl"} <= set(sparse)
    for name in sparse:
        assert sum(name in variants_for(t) for t in tasks) >= 2, name
    assert all(ON_EVERY_TASK in variants_for(t) and len(variants_for(t)) >= 2 for t in tasks)
    dense = set(algorithms.VARIANTS) - set(sparse)
    assert all(n not in variants_for(t) for n in dense for t in tasks[1:])


# Metrics that are NaN by design when no episode finished in an iteration.
MAY_BE_NAN = ("train/episode_return", "train/episode_length")




def _changed(a, b) -> bool:
    return any(not np.allclose(x, y) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def run_every_variant(env_name: str, extra=()):
    """`-> {variant: (trainer, state0, state, metrics [ITERS])}` for every variant of `variants_for`."""
    trainers = {name: Trainer(parse_overrides([f"ENV={env_name}", f"ALGO={name}"] + TINY + list(extra)))
                for name in variants_for(env_name)}
    collect = {}                                    # env reward mode -> one compiled collect
    out = {}
    for name, t in trainers.items():
        key0 = jax.random.PRNGKey(0)
        state0 = state = compile_fast(t.init, key0)(key0)   # jitted: eager MJX/combat resets cost more
        if t.variant.env_reward not in collect:
            collect[t.variant.env_reward] = compile_fast(t.collect_from, state.params.actor, state.rollout, state.key)
        label, learn = jax.jit(t.label), None
        history = []
        for _ in range(ITERS):
            rollout, key, traj, pairs = collect[t.variant.env_reward](state.params.actor, state.rollout, state.key)
            state = state._replace(rollout=rollout, key=key)
            p, valid = label(state, pairs)
            learn = learn or compile_fast(t.learn, state, traj, pairs, p, valid)
            state, metrics = learn(state, traj, pairs, p, valid)
            history.append(jax.device_get(metrics))
        metrics = {k: np.stack([h[k] for h in history]) for k in history[0]}
        out[name] = (t, state0, state, metrics)
    return out


def check_variant_run(name, trainer, state0, state, metrics):
    """What every variant must do on every task; raises AssertionError naming the variant."""
    for key, value in metrics.items():
        if key not in MAY_BE_NAN:
            assert np.isfinite(value).all(), f"{name}: {key} = {value}"
    assert (metrics["train/episodes"] > 0).all(), name          # 4-step episodes in 8-step rollouts
    assert np.isfinite(metrics["train/episode_return"]).all(), name
    assert _changed(state0.params.actor, state.params.actor), f"{name}: actor did not move"
    assert _changed(state0.params.critic, state.params.critic), f"{name}: critic did not move"
    assert int(state.iteration) == ITERS, name
    if trainer.source.uses_preferences:
        assert (metrics["rm/valid_pairs"][-1] > 0), f"{name}: no labelled pairs"
        assert _changed(state0.rm_state, state.rm_state), f"{name}: reward model did not move"
        assert np.isfinite(metrics["rm/pref_loss"]).all(), name
    else:
        assert "rm/pref_loss" not in metrics, name
    if "adv/prop42_gap" in metrics:               # IPL sources, exact local delta: Prop. 4.2 holds
        assert metrics["adv/prop42_gap"].max() < 1e-3, f"{name}: {metrics['adv/prop42_gap']}"
    if trainer.variant.reward_source == "learned_bt":  # SL-MAPPO: the ensemble's bounded reward
        assert (np.abs(metrics["train/reward_mean"]) < 1.0).all(), name
    if not trainer.policy.discrete:                    # the action diagnostics, fractions of entries
        for key in ("policy/action_sat", "policy/mean_sat"):
            assert ((0.0 <= metrics[key]) & (metrics[key] <= 1.0)).all(), f"{name}: {key}"
        assert (metrics["policy/std"] > 0).all() and (metrics["adv/raw_std"] >= 0).all(), name
    if trainer.variant.policy_loss == "awbc":          # AWBC reads the IPL Q_tot - V_tot, not zeros
        assert "awbc/weight_mean" in metrics and "ppo/clip_frac" not in metrics, name
        assert not np.allclose(metrics["awbc/weight_mean"], 1.0), name
    else:
        assert "ppo/clip_frac" in metrics, name
