"""Algorithm variants: each is a reward source x advantage stream x policy loss, not a loop.

    VARIANTS["imap"] = Variant("imap", reward_source="implicit_ipl", advantage="local")

The training loop (`train.py`) reads these fields and never branches on variant names:
- `env_reward`: which reward the env emits ('sparse' for every sparse-reward method; the judges
  always see the episode's summed env reward).
- `reward_source` picks an entry of `REWARD_SOURCES`: a factory `(env, config) -> source` whose
  object provides `uses_preferences`, `has_local`, `init(key)`, `update_step(state, episodes_a, episodes_b,
  p_a_better, valid) -> (state, metrics)` and `rewards(state, traj) -> RewardOut`.
- `advantage`: 'global' (every actor gets A_tot) or 'local' (actor i gets A^loc_i; needs a source
  with local rewards).
- `policy_loss` picks an entry of `ppo.POLICY_LOSSES`.

Adding a variant: one `Variant(...)` line below; a new reward source (e.g. `learned_bt`, the
SL-MAPPO BT ensemble) adds its factory to `REWARD_SOURCES`, a new policy loss (`awbc`,
Online-IPL) its function to `ppo.POLICY_LOSSES`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict

import jax.numpy as jnp

from imap_jax.bt_reward_model import BTRewardModel
from imap_jax.reward_model import IPLRewardModel, RewardOut


@dataclass(frozen=True)
class Variant:
    name: str
    reward_source: str      # sparse | dense | implicit_ipl | learned_bt
    advantage: str          # global | local
    policy_loss: str = "ppo"  # ppo | awbc
    env_reward: str = "sparse"  # which reward the env emits: sparse | dense
    description: str = ""


class EnvRewardSource:
    """The env's own reward (sparse or dense) as the global reward; no model, no local rewards."""

    uses_preferences = False
    has_local = False

    def init(self, key):
        del key
        return ()

    def update_step(self, state, episodes_a, episodes_b, p_a_better, valid):
        del episodes_a, episodes_b, p_a_better, valid
        return state, {}

    def rewards(self, state, traj) -> RewardOut:
        del state
        return RewardOut(traj.reward, None, None, None, jnp.zeros_like(traj.reward))


REWARD_SOURCES: Dict[str, Callable] = {
    "sparse": lambda env, config: EnvRewardSource(),
    "dense": lambda env, config: EnvRewardSource(),
    "implicit_ipl": IPLRewardModel,
    "learned_bt": BTRewardModel,
}

_ALL = (
    Variant("imap", "implicit_ipl", "local",
            description="IMAP-LA: IPL implicit rewards, dual advantage streams (the default)"),
    Variant("imap_ga", "implicit_ipl", "global",
            description="IMAP-GA: IPL implicit rewards, one global advantage for every actor"),
    Variant("sparse_mappo", "sparse", "global",
            description="SparseMAPPO: MAPPO on the sparse episodic reward itself"),
    Variant("dense_mappo", "dense", "global", env_reward="dense",
            description="MAPPO on the dense reward (an upper bound the paper does not report)"),
    Variant("sl_mappo", "learned_bt", "global",
            description="SL-MAPPO: BT reward-model ensemble's per-step reward, global advantage"),
    Variant("online_ipl", "implicit_ipl", "global", policy_loss="awbc",
            description="Online-IPL: IPL Q_tot/V_tot online, policies by advantage-weighted BC"),
)

VARIANTS: Dict[str, Variant] = {v.name: v for v in _ALL}


def make_reward_source(variant: Variant, env, config):
    """Instantiate the variant's reward source."""
    if variant.reward_source not in REWARD_SOURCES:
        raise KeyError(f"reward source {variant.reward_source!r} of ALGO={variant.name} is not registered")
    return REWARD_SOURCES[variant.reward_source](env, config)
