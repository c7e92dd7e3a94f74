"""How good are the implicit rewards? Per-seed diagnostics of the IPL reward model while it trains.

Every `DIAG_EVERY` iterations (default: every host chunk) this collects one rollout batch per seed
under the current policy (the training state is not changed) and prints, per seed:

- `adv/prop42_gap`, `rm/decomp_gap`: Proposition 4.2's residuals (`Trainer.advantages`, as in training).
- `corr(R, r_env)`: correlation over steps of the implicit global reward `R_t` with the env's
  dense step reward (which no learner sees under sparse rewards; it is recovered from the dense
  episode return the env reports). Near 1: the reward model ranks steps as the task does.
- per agent i: the mixer weight `w_i`, `corr(r_i, r_env)`, the std of the local reward `r_i`,
  the std of the local advantage `A_i` (before advantage normalisation) and `corr(A_i, A_tot)`.
  Local rewards whose state-dependent parts cancel across agents (BT and chi^2 constrain only
  `sum_i w_i r_i`) show up as large `std r_i` with low `corr(A_i, A_tot)`.

    .venv/bin/python experiments/reward_diagnostics.py                      # the reduced budget of
    .venv/bin/python experiments/reward_diagnostics.py SEEDS=3 TOTAL_STEPS=480000 LOCAL_CHI2_COEF=0.5

Any Config key overrides `experiments/imap_vs_sparse_halfcheetah.REDUCED_BUDGET`; `DIAG_EVERY=<iters>`.
Writes `runs/reward_diagnostics_<time>/diagnostics.jsonl` (one line per seed and check) beside the run.

    .venv/bin/python experiments/reward_diagnostics.py RUN=<run folder>            # no training

With `RUN=` the same diagnostics are computed, one line per seed, at every checkpoint a finished
or running run folder keeps (`CKPT_KEEP`, default the last 3), from its saved TrainState.

    .venv/bin/python experiments/reward_diagnostics.py RUN=<run a> POLICY_FROM=<run b>

scores run a's reward model (and critic) on rollouts that run b's newest actors collect (seed i
of b drives seed i of a; same env, seed count and actor shapes): two reward models compared on
one set of behaviours, e.g. SL-MAPPO's hopping gait against an IMAP run that stands still.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from experiments.imap_vs_sparse_halfcheetah import REDUCED_BUDGET  # noqa: E402
from imap_jax import (  # noqa: E402
    CKPT_DIR, METRICS_FILE, Checkpointer, Trainer, config_of, load_checkpoint, parse_overrides, read_jsonl, run,
    split_keys,
)


def dense_step_reward(traj):
    """The env's dense reward of each step from the running dense episode return.
    `-> (r [T, E], valid [T, E])`; step 0 of the batch has no predecessor and is invalid."""
    prev_ret = jnp.concatenate([jnp.zeros_like(traj.episode_return[:1]), traj.episode_return[:-1]])
    prev_done = jnp.concatenate([jnp.ones_like(traj.done[:1]), traj.done[:-1]])
    r = traj.episode_return - jnp.where(prev_done, 0.0, prev_ret)
    valid = jnp.ones_like(r, bool).at[0].set(False)   # an episode's first step counts from 0: valid
    return r, valid


def _corr(x, y, mask):
    m = mask.astype(jnp.float32)
    n = jnp.maximum(jnp.sum(m), 1.0)
    mx, my = jnp.sum(m * x) / n, jnp.sum(m * y) / n
    cov = jnp.sum(m * (x - mx) * (y - my)) / n
    sx = jnp.sqrt(jnp.sum(m * (x - mx) ** 2) / n)
    sy = jnp.sqrt(jnp.sum(m * (y - my) ** 2) / n)
    return cov / jnp.maximum(sx * sy, 1e-8)


def make_diagnose(trainer: Trainer):
    def diagnose(state, behaviour=None):
        """One seed's state -> dict of scalars / `[N]` per-agent arrays. `behaviour`: another
        run's TrainState (same env and actor shapes) whose actor collects the rollout that this
        state's reward model and critic are scored on; None: this state's own actor."""
        collector = state if behaviour is None else behaviour
        _, _, traj, _ = trainer.collect_from(collector.params.actor, collector.rollout, collector.key)
        rewards = trainer.source.rewards(state.rm_state, traj)
        r_env, valid = dense_step_reward(traj)
        adv = trainer.advantages(state.params.critic, state.value_norm, traj, rewards)
        adv_tot, adv_local = adv.adv_tot, adv.adv_local
        out = {"corr_R_env": _corr(rewards.global_reward, r_env, valid),
               "R_std": jnp.std(rewards.global_reward), "A_tot_std": jnp.std(adv_tot), **adv.checks}
        if rewards.local_reward is not None:
            n = rewards.local_reward.shape[-1]
            per = lambda f: jnp.stack([f(i) for i in range(n)])  # noqa: E731
            out.update({
                "w": jnp.mean(rewards.weights, axis=(0, 1)),
                "corr_r_env": per(lambda i: _corr(rewards.local_reward[..., i], r_env, valid)),
                "r_std": jnp.std(rewards.local_reward, axis=(0, 1)),
                "A_std": jnp.std(adv_local, axis=(0, 1)),
                "corr_A_Atot": per(lambda i: _corr(adv_local[..., i], adv_tot, valid)),
            })
        return out

    return jax.jit(jax.vmap(diagnose))


def behaviour_of(policy_from: Path, config, state):
    """The newest TrainState of run folder `policy_from`, checked to drive `state`'s trainer:
    same env, seed count and actor parameter shapes (else a one-line ValueError)."""
    other_config, _, other, _ = load_checkpoint(policy_from)
    if (other_config.env, other_config.seeds) != (config.env, config.seeds):
        raise ValueError(f"POLICY_FROM={policy_from} ran ENV={other_config.env} SEEDS={other_config.seeds}; "
                         f"the scored run has ENV={config.env} SEEDS={config.seeds}")
    shapes = lambda tree: jax.tree_util.tree_map(lambda x: x.shape, tree)  # noqa: E731
    if shapes((other.params.actor, other.rollout)) != shapes((state.params.actor, state.rollout)):
        raise ValueError(f"POLICY_FROM={policy_from}: its actor or rollout shapes differ from the scored run's")
    return other


def diagnose_run(run_dir: Path, policy_from: Path = None) -> None:
    """The diagnostics at each checkpoint `run_dir` keeps, one JSON line per seed (printed). With
    `policy_from`, every checkpoint is scored on rollouts of that run's newest actors instead."""
    config = config_of(run_dir)
    diagnose = make_diagnose(Trainer(config))
    ckpt = Checkpointer(run_dir / CKPT_DIR)
    steps = ckpt.steps()
    ckpt.close()
    behaviour = None
    for step in steps:
        _, _, state, iteration = load_checkpoint(run_dir, step)
        if policy_from is not None and behaviour is None:
            behaviour = behaviour_of(policy_from, config, state)
        d = jax.device_get(diagnose(state, behaviour))
        for s in range(config.seeds):
            row = {"run": run_dir.name, "iteration": int(iteration), "seed": s,
                   **({} if policy_from is None else {"policy_from": Path(policy_from).name}),
                   **{k: np.asarray(v[s]).round(4).tolist() for k, v in d.items()}}
            print(json.dumps(row), flush=True)


def main(argv):
    own, overrides = split_keys(argv, ("diag_every", "run", "policy_from"))
    if "run" in own:
        policy_from = Path(own["policy_from"]) if "policy_from" in own else None
        try:
            diagnose_run(Path(own["run"]), policy_from)
        except ValueError as error:
            sys.exit(f"reward_diagnostics: {error}")
        return
    if "policy_from" in own:
        sys.exit("reward_diagnostics: POLICY_FROM= goes with RUN=")
    cfg = parse_overrides(list(REDUCED_BUDGET) + ["ALGO=imap"] + overrides)
    every = int(own["diag_every"]) if "diag_every" in own else cfg.chunk_iters
    out = Path("runs") / f"reward_diagnostics_{time.strftime('%Y%m%d_%H%M%S', time.gmtime())}"
    diagnose = make_diagnose(Trainer(cfg))
    log_path = out / "diagnostics.jsonl"

    def on_chunk(state, iteration):
        if iteration % every:
            return
        d = jax.device_get(diagnose(state))
        rows = read_jsonl(out / "run" / METRICS_FILE)
        recent = np.array([r["train/episode_return_per_seed"] for r in rows[-every:]], dtype=float)
        ret = np.nanmean(recent, axis=0)
        with open(log_path, "a") as log:
            for s in range(cfg.seeds):
                row = {"iteration": iteration, "seed": s, "return": round(float(ret[s]), 2),
                       **{k: np.asarray(v[s]).round(4).tolist() for k, v in d.items()}}
                log.write(json.dumps(row) + "\n")
                print(json.dumps(row), flush=True)

    out.mkdir(parents=True, exist_ok=True)
    summary = run(cfg, run_dir=out / "run", progress=False, on_chunk=on_chunk)
    print(f"final return (mean over seeds) {summary['final_return']}; wrote {log_path}")


if __name__ == "__main__":
    main(sys.argv[1:])
