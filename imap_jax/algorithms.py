"""Algorithm variants: each is a reward source x advantage stream x policy loss, not a loop.

    VARIANTS["imap"] = Variant("imap", reward_source="implicit_ipl", advantage="local")

The training loop (`train.py`) reads these fields and never branches on variant names:
- `env_reward`: which reward the env emits ('sparse' for every sparse-reward method; the judges
  always see the episode's summed env reward).
- `reward_source` picks an entry of `REWARD_SOURCES`: a factory `(env, settings, gamma,
  share_params) -> RewardSource` (`settings`: the `reward_model.RewardModelSettings`; the protocol
  below: `init`, `update_step` and `rewards`, the same arguments for every source).
- `advantage`: 'global' (every actor gets A_tot) or 'local' (actor i gets A^loc_i; needs a source
  with local rewards).
- `policy_loss` picks an entry of `ppo.POLICY_LOSSES`.

Adding a variant: one `Variant(...)` line below; a new reward source (e.g. `learned_bt`, the
SL-MAPPO BT ensemble) adds its factory to `REWARD_SOURCES`, a new policy loss (`awbc`,
Online-IPL) its function to `ppo.POLICY_LOSSES`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Dict, Optional, Protocol, Tuple, runtime_checkable

import jax
import jax.numpy as jnp

from imap_jax.bt_reward_model import BTRewardModel
from imap_jax.keys import ConfigError
from imap_jax.reward_model import IPLRewardModel, RewardModelSettings, RewardOut
from imap_jax.rollout import EpisodeBatch, Transition


@dataclass(frozen=True)
class Variant:
    name: str
    reward_source: str      # sparse | dense | implicit_ipl | learned_bt
    advantage: str          # global | local
    policy_loss: str = "ppo"  # ppo | awbc
    env_reward: str = "sparse"  # which reward the env emits: sparse | dense
    description: str = ""


Transitions = Tuple[jax.Array, jax.Array, jax.Array]   # (obs [M, N, O], action [M, N, ...], global_state [M, S])


@runtime_checkable
class RewardSource(Protocol):
    """Where a variant's rewards come from: the env, or a reward model trained on preferences.

    The trainer calls `update_step` RM_STEPS times per iteration (a `lax.scan`) on minibatches of
    labelled pairs, then `rewards` on the rollout batch; every source takes the same arguments.
    """

    uses_preferences: bool   # trained on labelled pairs (the trainer samples and labels them)
    has_local: bool          # `rewards` gives local rewards r_i and weights w_i (local advantages)
    uses_transitions: bool   # `update_step` reads `transitions` (else it is given None)

    def init(self, key: jax.Array) -> Any:
        """The source's state (a pytree; `()` for none)."""

    def update_step(self, state: Any, episodes_a: EpisodeBatch, episodes_b: EpisodeBatch,
                    p_a_better: jax.Array, valid: jax.Array,
                    transitions: Optional[Transitions] = None) -> Tuple[Any, Dict[str, jax.Array]]:
        """One update on a minibatch of P pairs (`episodes_* [P, L, ...]`, `p_a_better`, `valid [P]`)
        and, when `uses_transitions`, M collected transitions: `-> (state, metrics of [] arrays)`."""

    def rewards(self, state: Any, traj: Transition) -> RewardOut:
        """The rewards of a rollout batch `[T, E, ...]`."""


class EnvRewardSource:
    """The env's own reward (sparse or dense) as the global reward; no model, no local rewards."""

    uses_preferences = False
    has_local = False
    uses_transitions = False

    def init(self, key):
        del key
        return ()

    def update_step(self, state, episodes_a, episodes_b, p_a_better, valid, transitions=None):
        del episodes_a, episodes_b, p_a_better, valid, transitions
        return state, {}

    def rewards(self, state, traj) -> RewardOut:
        del state
        return RewardOut(traj.reward, None, None, None, jnp.zeros_like(traj.reward))


REWARD_SOURCES: Dict[str, Callable[[Any, RewardModelSettings, float, bool], RewardSource]] = {
    "sparse": lambda env, settings, gamma, share_params: EnvRewardSource(),
    "dense": lambda env, settings, gamma, share_params: EnvRewardSource(),
    "implicit_ipl": IPLRewardModel,
    "learned_bt": lambda env, settings, gamma, share_params: BTRewardModel(env, settings),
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


def get_variant(name: str) -> Variant:
    """The variant `ALGO=name`; ConfigError naming the known ones (the one check of the name)."""
    if name not in VARIANTS:
        raise ConfigError(f"ALGO={name} is unknown; choose one of {', '.join(sorted(VARIANTS))}.")
    return VARIANTS[name]


def make_reward_source(variant: Variant, env, settings: RewardModelSettings, gamma: float,
                       share_params: bool) -> RewardSource:
    """Instantiate the variant's reward source (GAMMA: the MDP's discount; SHARE_PARAMS)."""
    if variant.reward_source not in REWARD_SOURCES:
        raise KeyError(f"reward source {variant.reward_source!r} of ALGO={variant.name} is not registered")
    return REWARD_SOURCES[variant.reward_source](env, settings, gamma, share_params)
