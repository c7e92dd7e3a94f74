"""The IPL reward model on a fixed set of episodes: does it learn, and does it stay stable?

Collects episodes of halfcheetah_2x3 (the reduced budget of `imap_vs_sparse_halfcheetah.py`: 200-step
episodes) under the initial policy, holds out 20% of them, then fits the reward model alone
(Algorithm 1's inner loop: Q-step then V-step on pairs labelled by the rule judge) for STEPS
gradient steps, once per variant, and prints every REPORT steps:

- held-out pair accuracy: on every pair of held-out episodes with different returns, does the
  discounted implicit return S = sum_t gamma^t R_t rank them as their true returns do;
- corr(S, return) over the held-out episodes;
- the scale of Q_tot and V_tot (mean and std over steps): the Q/V chase, when it diverges, shows
  here first.

    .venv/bin/python experiments/reward_model_offline.py                # literal vs target nets vs defaults
    .venv/bin/python experiments/reward_model_offline.py STEPS=6000 VARIANTS="RM_TAU=1;RM_TAU=0.005 RM_LR=1e-3"

VARIANTS is a `;`-separated list of space-separated Config overrides (default: the literal reward
model, then target networks, then target networks + input LayerNorm + small output init);
other Config keys apply to every variant. EPISODES (default 1280) episodes are collected.
"""
from __future__ import annotations

import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import envs  # noqa: E402
from experiments.imap_vs_sparse_halfcheetah import REDUCED_BUDGET  # noqa: E402
from imap_jax import algorithms, networks  # noqa: E402
from imap_jax.config import parse_overrides  # noqa: E402
from imap_jax.reward_model import RewardModelSettings, discounted_sum  # noqa: E402
from imap_jax.rollout import gather_episodes  # noqa: E402
from imap_jax.train import Trainer  # noqa: E402

LITERAL = "RM_TAU=1 RM_INPUT_NORM=false RM_OUT_SCALE=1"           # Algorithm 1 as written
EXTRA = {"steps": 3000, "report": 600, "episodes": 1280,
         "variants": f"{LITERAL};RM_TAU=0.005 RM_INPUT_NORM=false RM_OUT_SCALE=1;"
                     "RM_TAU=0.005 RM_INPUT_NORM=true RM_OUT_SCALE=0.01"}
HELD_OUT = 0.2
CHUNK = 100  # gradient steps per jitted call


def collect_episodes(config, num_episodes: int, key):
    """Episodes of the initial policy, copied off the trainer's tape: an `EpisodeBatch [P, L, ...]`."""
    trainer = Trainer(config)
    state = jax.jit(trainer.init)(key)
    collect = jax.jit(trainer.collect)
    length = trainer.env.episode_length
    seen, parts, count = set(), [], 0
    while count < num_episodes:
        state, _, _ = collect(state)
        index = jax.device_get(state.rollout.index)
        oldest = int(state.rollout.counter) - trainer.tape_len
        new = [s for s in np.nonzero(index.filled)[0]
               if (int(index.env[s]), int(index.start[s])) not in seen and int(index.start[s]) >= oldest]
        seen.update((int(index.env[s]), int(index.start[s])) for s in new)
        if new:
            parts.append(jax.device_get(gather_episodes(state.rollout.tape, state.rollout.index,
                                                        jnp.asarray(new, jnp.int32), length)))
            count += len(new)
    data = jax.tree_util.tree_map(lambda *x: np.concatenate(x)[:num_episodes], *parts)
    return jax.tree_util.tree_map(jnp.asarray, data)


def fit(config, data, steps: int, report: int, key):
    """Fit one reward model on the training split; yields `(step, stats dict)` every `report` steps."""
    env = envs.make(config.env, reward="sparse", **config.env_kwargs)
    source = algorithms.make_reward_source(algorithms.get_variant("imap"), env, RewardModelSettings.of(config),
                                           config.gamma, config.share_params)
    num = data.sparse_return.shape[0]
    num_train = int(num * (1 - HELD_OUT))
    take = lambda ids: jax.tree_util.tree_map(lambda x: x[ids], data)  # noqa: E731

    @jax.jit
    def train(rm, key):
        def step(rm, k):
            ka, kb = jax.random.split(k)
            a = jax.random.randint(ka, (config.rm_pairs,), 0, num_train)
            b = jax.random.randint(kb, (config.rm_pairs,), 0, num_train)
            ra, rb = data.sparse_return[a], data.sparse_return[b]
            return source.update_step(rm, take(a), take(b), (ra > rb).astype(jnp.float32), ra != rb)
        return jax.lax.scan(step, rm, jax.random.split(key, CHUNK))

    @jax.jit
    def score(rm):
        ep = take(jnp.arange(num_train, num))
        params = rm.params._replace(v=rm.target.v)
        r, q_tot, q, v_next, (w, b) = source.implicit_rewards(
            params, ep.obs, ep.action, ep.next_obs, ep.global_state, ep.next_global_state, ep.terminated)
        v_tot = networks.mix((w, b), v_next)              # V_tot(s_{t+1}) (linear mixer)
        return discounted_sum(r, ep.mask, config.gamma), q_tot, v_tot

    ret = np.asarray(data.sparse_return[num_train:])
    ii, jj = np.triu_indices(len(ret), 1)
    differ = ret[ii] != ret[jj]
    rm = source.init(key)
    for chunk in range(steps // CHUNK):
        key, sub = jax.random.split(key)
        rm, metrics = train(rm, sub)
        done = (chunk + 1) * CHUNK
        if done % report == 0 or done == steps:
            s, q_tot, v_tot = map(np.asarray, score(rm))
            acc = float(np.mean((np.sign(s[ii] - s[jj]) == np.sign(ret[ii] - ret[jj]))[differ]))
            yield done, {
                "train_acc": float(np.mean(metrics["rm/pref_acc"])), "heldout_acc": acc,
                "corr": float(np.corrcoef(s, ret)[0, 1]),
                "q": (float(q_tot.mean()), float(q_tot.std())), "v": (float(v_tot.mean()), float(v_tot.std())),
            }


def main(argv):
    extra, overrides = dict(EXTRA), []
    for arg in argv:
        key, _, value = arg.partition("=")
        if key.lower() in extra:
            extra[key.lower()] = value if key.lower() == "variants" else int(float(value))
        else:
            overrides.append(arg)
    variants = [v.split() for v in extra["variants"].split(";") if v.strip()]
    base = list(REDUCED_BUDGET) + ["ALGO=imap", "SEEDS=1"] + overrides
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs; {' '.join(base)}")
    start = time.time()
    data = collect_episodes(parse_overrides(base), extra["episodes"], jax.random.PRNGKey(0))
    returns = np.asarray(data.sparse_return)
    print(f"{returns.shape[0]} episodes of the initial policy in {time.time() - start:.0f} s: "
          f"return {returns.mean():.1f} +- {returns.std():.1f}; {HELD_OUT:.0%} held out")
    for variant in variants:
        config = parse_overrides(base + variant)
        for step, st in fit(config, data, extra["steps"], extra["report"], jax.random.PRNGKey(1)):
            print(f"{' '.join(variant):28s} step {step:6d}: train acc {st['train_acc']:.3f}  held-out acc "
                  f"{st['heldout_acc']:.3f}  corr(S, return) {st['corr']:+.3f}  Q_tot {st['q'][0]:9.2f} +- "
                  f"{st['q'][1]:8.2f}  V_tot {st['v'][0]:9.2f} +- {st['v'][1]:8.2f}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
