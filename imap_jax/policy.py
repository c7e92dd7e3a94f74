"""Load a trained actor as a plain jit-able function: `imap_jax.load_policy(run_dir)`.

    import jax, envs, imap_jax
    policy = imap_jax.load_policy("runs/halfcheetah_2x3_imap_20261213_170000")
    env = envs.make(policy.env_name, **policy.env_kwargs)
    step = jax.jit(lambda s: env.step(s, policy(s.obs)))
    state = env.reset(jax.random.PRNGKey(0))
    for _ in range(env.episode_length):
        state = step(state)

What it reads: the run's `config.json` and `actor.msgpack`, the actor parameters of every seed
that the host loop writes at each checkpoint (`imap_jax.checkpoint.save_actor`); not the whole
TrainState. Runs written before that file existed, and `step=<iteration>`, fall back to the
orbax checkpoint.

The returned function acts for the agents of ONE env (vmap it for a batch):

    actions = policy(obs)                                 # obs [N, obs_size] -> [N, A] float
    actions = policy(obs, avail_actions)                  # combat: avail [N, K] -> [N] int32
    actions = policy(obs, key=key)                        # sampled instead of deterministic
    carry, actions = policy(obs, carry=carry)             # ACTOR=gru: carry [N, H]
    carry = policy.initial_carry()                        # zeros, at every episode start

Deterministic actions are those of `make eval`: the Gaussian mean clipped to the action bounds
[-1, 1], or the argmax over available actions. Sampled continuous actions are clipped as in the
rollout. Attributes: `recurrent`, `discrete`, `env_name`, `env_kwargs`, `config`, `iteration`,
`seed`, `params`, `num_agents`, `obs_size`.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import jax
import jax.numpy as jnp

import envs
from envs.core import ACTION_BOUND
from imap_jax import networks
from imap_jax.checkpoint import ACTOR_FILE, load_actor


def policy_network(config, env) -> networks.Policy:
    """The actor network of a run's config on `env` (the construction `train.Trainer` uses)."""
    return networks.make_policy(env, networks.NetworkSettings.of(config), config.share_params)


def make_policy_fn(network: networks.Policy, params):
    """`policy(obs, avail_actions=None, key=None, carry=None)` of one env; see the module doc."""
    num_agents = network.num_agents

    def policy(obs, avail_actions=None, key=None, carry=None):
        if network.discrete and avail_actions is None:
            raise TypeError("this policy acts on a combat scenario: pass avail_actions "
                            "[num_agents, num_actions] (state.avail_actions).")
        if network.recurrent and carry is None:
            raise TypeError("this policy is recurrent (ACTOR=gru): pass carry=policy.initial_carry() "
                            "at an episode start and the returned carry afterwards.")
        if avail_actions is None:
            avail_actions = jnp.ones((num_agents, network.avail_width), bool)
        inner = carry if network.recurrent else ()
        first = jnp.zeros((), bool)   # the caller resets the carry with initial_carry()
        if key is None:
            inner, action = network.mode_step(params, inner, obs, avail_actions, first)
        else:
            inner, action, _ = network.sample_step(params, inner, obs, avail_actions, first, key)
        if not network.discrete:
            action = jnp.clip(action, -ACTION_BOUND, ACTION_BOUND)
        return (inner, action) if network.recurrent else action

    policy.initial_carry = lambda: network.initial_carry(1)[0] if network.recurrent else None
    policy.recurrent, policy.discrete = network.recurrent, network.discrete
    policy.num_agents, policy.obs_size = network.num_agents, network.obs_size
    policy.params, policy.network = params, network
    return policy


def load_policy(run_dir: os.PathLike, seed: int = 0, step: Optional[int] = None):
    """The deterministic-or-sampled policy of seed `seed` of a run directory (see the module doc).

    `step=None` reads the newest exported actor (`actor.msgpack`); `step=<iteration>` reads that
    orbax checkpoint. Raises `FileNotFoundError` / `ValueError` with a sentence saying why."""
    from imap_jax.checkpoint import CONFIG_FILE, config_of

    run_dir = Path(run_dir)
    if not (run_dir / CONFIG_FILE).exists():
        raise FileNotFoundError(f"{run_dir} has no {CONFIG_FILE}; is it a run directory?")
    config = config_of(run_dir)
    if step is None and (run_dir / ACTOR_FILE).exists():
        all_params, iteration = load_actor(run_dir)
    else:   # an older run, or an earlier checkpoint: read the actor out of the full TrainState
        from imap_jax.evaluate import load_checkpoint

        _, _, state, iteration = load_checkpoint(run_dir, step)
        all_params = state.params.actor
    num_seeds = jax.tree_util.tree_leaves(all_params)[0].shape[0]
    if not 0 <= seed < num_seeds:
        raise ValueError(f"seed={seed} is out of range: {run_dir} holds {num_seeds} seed(s).")
    params = jax.tree_util.tree_map(lambda x: jnp.asarray(x[seed]), all_params)
    env = envs.make(config.env, **config.env_kwargs)
    policy = make_policy_fn(policy_network(config, env), params)
    policy.config, policy.iteration, policy.seed = config, int(iteration), seed
    policy.env_name, policy.env_kwargs = config.env, config.env_kwargs
    return policy
