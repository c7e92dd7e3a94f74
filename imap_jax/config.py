"""One frozen, validated run configuration; `KEY=value` overrides from the command line (the
one `KEY=value` parser, `key_value`, serves every command: train, sweep, eval, experiments; it and
`ConfigError` live in the bottom module `imap_jax.keys` and are re-exported here).

    cfg = parse_overrides(["ENV=halfcheetah", "ALGO=imap", "SEEDS=5"])   # -> Config
    cfg.num_iterations, cfg.batch_size, cfg.num_minibatches               # derived, computed once
    ppo.PPOSettings.of(cfg)                                               # one stage's keys

Sections. Each stage keeps its keys beside its code, in a `keys.Section` that checks its own
values: `ppo.PPOSettings`, `networks.NetworkSettings`, `reward_model.RewardModelSettings`,
`preferences.PreferenceSettings`, `judges.settings.JudgeSettings`. `Config` inherits every
section's fields and adds the run's own (what to run, the rollout, the returns' GAMMA /
GAE_LAMBDA / LOCAL_DELTA, SHARE_PARAMS, the host loop), so the keys stay one flat namespace (the
CLI, config.json, `Config.replace`, RESUME of existing run folders); it fills the per-family
defaults, runs every section's `check`, the checks across sections, and looks ALGO and JUDGE up
in their registries. The trainer hands each stage its section, which holds nothing else.

Fields left at `None` take the paper's defaults for the env family (Appendix C, Table
"Key hyperparameters"): MaMuJoCo lr 3e-4, minibatch 512, MLP 2x256; the combat grid lr 5e-4,
minibatch 256, hidden 128. `ACTOR=gru` swaps the actors for the paper's recurrent ones
(Dense(HIDDEN) -> GRU(GRU_HIDDEN=128) -> Dense(HIDDEN) -> output); its PPO minibatches are
groups of whole environments (`NUM_ENVS / num_minibatches` envs x ROLLOUT_LEN steps), or with
`RNN_CHUNK=L` groups of L-step chunks replayed from the rollout's stored hidden states. Every
check runs in `__post_init__`, before anything is compiled, and fails with one sentence that
says what to change. Keys prefixed `ENV_` are passed to
`envs.make` (e.g. `ENV_PHYSICS=fast` -> `envs.make(name, physics="fast")`).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Dict, Optional, Sequence, Tuple

import envs
from envs.core import OptionError, UnknownOptionError
from imap_jax import algorithms
from imap_jax.judges import registry
from imap_jax.judges.settings import JudgeSettings
# ConfigError and the KEY=value parser live in the bottom module imap_jax.keys; imported from here too
from imap_jax.keys import ConfigError, convert, key_value, need, split_keys  # noqa: F401
from imap_jax.networks import NetworkSettings
from imap_jax.ppo import PPOSettings
from imap_jax.preferences import PreferenceSettings
from imap_jax.reward_model import RewardModelSettings

COMBAT_FAMILY = "envs.combat"
ENV_PREFIX = "env_"

# Appendix C: per-family defaults for fields left at None.
FAMILY_DEFAULTS: Dict[str, Dict[str, Any]] = {
    "continuous": {"lr": 3e-4, "minibatch_size": 512, "hidden": 256},
    "combat": {"lr": 5e-4, "minibatch_size": 256, "hidden": 128},
}

# ADV_NORM was a boolean; old configs (true/false) still load
ADV_NORM_ALIASES = {"true": "joint", "false": "none", "1": "joint", "0": "none"}

# every stage's section, in the order their checks run
SECTIONS = (PPOSettings, NetworkSettings, RewardModelSettings, PreferenceSettings, JudgeSettings)


@dataclass(frozen=True)
class Config(PPOSettings, NetworkSettings, RewardModelSettings, PreferenceSettings, JudgeSettings):
    """Every knob of a run: the sections' keys (inherited) and the run's own below. CLI keys are
    the field names in any case (`TOTAL_STEPS=1e6`)."""

    # what to run
    env: str = "halfcheetah"
    algo: str = "imap"
    seeds: int = 1
    seed: int = 0
    total_steps: int = 10_000_000
    env_options: Tuple[Tuple[str, Any], ...] = ()
    # rollout
    num_envs: int = 64
    rollout_len: int = 128
    buffer_episodes: Optional[int] = None
    tape_len: Optional[int] = None
    stagger: bool = False       # random warm-up steps per env at init: episode phases decorrelated
    # returns and advantages (GAMMA is the MDP's discount: the critic's, and the reward model's)
    gamma: float = 0.99
    gae_lambda: float = 0.95
    local_delta: str = "exact"
    share_params: bool = True   # one set of weights for every agent: actors, critic inputs, q_i / v_i
    # host loop
    split_update: bool = False  # collect -> labels on the host -> learn, with any judge (JUDGE=llm always)
    chunk_iters: int = 10
    out_dir: str = "runs"
    # checkpoints and the NaN guard (imap_jax/host.py, docs/runs.md)
    ckpt_every: int = 10
    ckpt_keep: int = 3
    loss_limit: float = 1e8

    # derived (computed once in __post_init__)
    family: str = field(init=False, default="")
    batch_size: int = field(init=False, default=0)
    num_minibatches: int = field(init=False, default=0)
    num_iterations: int = field(init=False, default=0)

    def __post_init__(self):
        try:
            canonical = envs.resolve(self.env)
        except envs.UnknownNameError as err:
            raise ConfigError(f"ENV={self.env} is unknown: {err}") from None
        family = "combat" if envs.family_of(canonical) == COMBAT_FAMILY else "continuous"
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731  (frozen dataclass)
        set_("env", canonical)
        set_("family", family)
        for key, value in FAMILY_DEFAULTS[family].items():
            if getattr(self, key) is None:
                set_(key, value)
        set_("batch_size", self.num_envs * self.rollout_len)
        set_("adv_norm", ADV_NORM_ALIASES.get(str(self.adv_norm).lower(), self.adv_norm))
        for key, value in JudgeSettings.of(self).filled(self.out_dir).items():
            set_(key, value)
        self.check()
        set_("num_minibatches", self.batch_size // self.minibatch_size)
        set_("num_iterations", self.total_steps // self.batch_size)

    def check(self) -> None:
        """The registries' lookups, each section's own checks, then the run's and those across
        sections (one sentence each, naming the key); run once, when the Config is built."""
        variant = algorithms.get_variant(self.algo)
        registry.get_factory(self.judge)
        for section in SECTIONS:
            section.of(self).check()
        for key in ("seeds", "num_envs", "rollout_len", "chunk_iters", "ckpt_every", "ckpt_keep"):
            need(getattr(self, key) >= 1, f"{key.upper()}={getattr(self, key)} must be at least 1.")
        need(self.loss_limit > 0, f"LOSS_LIMIT={self.loss_limit} must be positive.")
        need(0.0 <= self.gamma < 1.0, f"GAMMA={self.gamma} must be in [0, 1).")
        need(0.0 <= self.gae_lambda <= 1.0, f"GAE_LAMBDA={self.gae_lambda} must be in [0, 1].")
        need(self.local_delta in ("exact", "paper"),
             f"LOCAL_DELTA={self.local_delta} is unknown; choose exact or paper.")
        for size_key in ("buffer_episodes", "tape_len"):
            value = getattr(self, size_key)
            need(value is None or value >= 2, f"{size_key.upper()}={value} must be at least 2.")
        # across sections: the rollout batch against PPO's minibatches, the GRU's replay, the V-step
        need(self.rm_v_data != "rollout" or self.batch_size >= self.rm_steps,
             f"RM_V_DATA=rollout splits the NUM_ENVS*ROLLOUT_LEN={self.batch_size} collected steps into "
             f"RM_STEPS={self.rm_steps} V-step minibatches; lower RM_STEPS to at most {self.batch_size}.")
        need(self.batch_size % self.minibatch_size == 0,
             f"MINIBATCH_SIZE={self.minibatch_size} does not divide the batch "
             f"NUM_ENVS*ROLLOUT_LEN={self.batch_size}; pick a divisor of {self.batch_size}.")
        need(self.total_steps >= self.batch_size,
             f"TOTAL_STEPS={self.total_steps} is below one iteration ({self.batch_size} steps); "
             f"raise it or lower NUM_ENVS*ROLLOUT_LEN.")
        num_mb = self.batch_size // self.minibatch_size   # num_minibatches is derived after validation
        if self.actor == "gru" and self.rnn_chunk:
            need(self.rollout_len % self.rnn_chunk == 0,
                 f"RNN_CHUNK={self.rnn_chunk} must divide ROLLOUT_LEN={self.rollout_len} (PPO replays "
                 f"each env's rollout in chunks of RNN_CHUNK steps).")
            chunks = self.rollout_len // self.rnn_chunk * self.num_envs
            need(chunks % num_mb == 0,
                 f"ACTOR=gru RNN_CHUNK={self.rnn_chunk} cuts the batch into {chunks} chunks "
                 f"(ROLLOUT_LEN/RNN_CHUNK*NUM_ENVS), which the {num_mb} minibatches "
                 f"(NUM_ENVS*ROLLOUT_LEN/MINIBATCH_SIZE) must divide; pick MINIBATCH_SIZE as RNN_CHUNK "
                 f"times a divisor of {chunks}.")
        elif self.actor == "gru":
            divisors = [k for k in range(1, self.num_envs + 1) if self.num_envs % k == 0]
            need(self.num_envs % num_mb == 0,
                 f"ACTOR=gru takes PPO minibatches of whole environments, so the {num_mb} minibatches "
                 f"(NUM_ENVS*ROLLOUT_LEN/MINIBATCH_SIZE) must divide NUM_ENVS={self.num_envs}; set "
                 f"MINIBATCH_SIZE to ROLLOUT_LEN={self.rollout_len} times a divisor of NUM_ENVS "
                 f"({', '.join(str(self.rollout_len * k) for k in divisors)}), or set RNN_CHUNK.")
        self._check_env_options(variant)
        # across sections and the registry: Online-IPL's policy-loss keys need its loss
        awbc_set = self.awbc_beta is not None or self.awbc_norm
        need(not awbc_set or variant.policy_loss == "awbc",
             f"AWBC_BETA / AWBC_NORM set the advantage-weighted BC of Online-IPL; ALGO={self.algo} has no "
             f"such loss (use ALGO=online_ipl, or leave them unset).")

    def _check_env_options(self, variant: algorithms.Variant) -> None:
        """Every `ENV_*` key against the env family's options (`envs.check_options`: names, types,
        ranges), here, before a run folder exists or anything is built; one sentence naming the key."""
        if "reward" in self.env_kwargs:   # train.Trainer builds the env with the reward ALGO needs
            raise ConfigError(f"ENV_REWARD={_shown(self.env_kwargs['reward'])} cannot be set: ALGO={self.algo} "
                              f"trains on the env's {variant.env_reward} reward "
                              f"(ALGO=dense_mappo on the dense one); drop ENV_REWARD.")
        try:
            envs.check_options(self.env, **self.env_kwargs)
        except UnknownOptionError as err:
            valid = ", ".join(f"ENV_{k.upper()}" for k in err.valid if k != "reward")
            raise ConfigError(f"ENV={self.env}: ENV_{err.key.upper()} is not one of its options; "
                              f"its options are {valid}.") from None
        except OptionError as err:
            raise ConfigError(f"ENV={self.env}: ENV_{err.key.upper()}={_shown(err.value)} {err.problem}.") from None
        except (TypeError, ValueError) as err:   # a family check that names no option
            keys = " ".join(f"ENV_{k.upper()}={_shown(v)}" for k, v in self.env_options)
            raise ConfigError(f"{keys} cannot be used with ENV={self.env}: {err}.") from None

    # -- helpers -----------------------------------------------------------------------------
    @property
    def env_kwargs(self) -> Dict[str, Any]:
        """Keyword overrides for `envs.make` (from `ENV_*` keys)."""
        return dict(self.env_options)

    def to_dict(self) -> Dict[str, Any]:
        """JSON-serialisable view (for run directories and checkpoint metadata)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["env_options"] = dict(self.env_options)
        return out

    @classmethod
    def from_dict(cls, saved: Dict[str, Any]) -> "Config":
        """The Config of a `to_dict()` (e.g. a run directory's config.json), validated again.
        Derived fields and keys that are not Config fields (e.g. `env_physics`) are ignored."""
        init_fields = {f.name for f in dataclasses.fields(cls) if f.init}
        values = {k: v for k, v in saved.items() if k in init_fields}
        values["env_options"] = tuple(sorted(dict(saved.get("env_options", {})).items()))
        return cls(**values)

    def replace(self, **changes) -> "Config":
        """A new validated Config with some fields changed."""
        init_fields = {f.name for f in dataclasses.fields(self) if f.init}
        current = {k: getattr(self, k) for k in init_fields}
        return Config(**{**current, **changes})


def _convert(text: str, default: Any, name: str) -> Any:
    """Parse `text` into the type of the field `name` (whose default is `default`)."""
    hints = {f.name: f.type for f in dataclasses.fields(Config)}
    return convert(text, str(hints[name]), default, name,
                   example=FAMILY_DEFAULTS["continuous"].get(name, 128))


def _shown(value: Any) -> str:
    """An ENV_* value as it is written on the command line (`true`, `abc`, `8`)."""
    return str(value).lower() if isinstance(value, bool) else str(value)


def _env_value(text: str) -> Any:
    """ENV_* values: numbers and booleans parsed, everything else a string."""
    lowered = text.lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def parse_overrides(args: Sequence[str], base: Optional[Config] = None) -> Config:
    """Build a Config from `KEY=value` strings (case-insensitive keys).

    Raises ConfigError for a malformed argument, an unknown key, or an invalid value.
    """
    init_fields = {f.name: f for f in dataclasses.fields(Config) if f.init}
    defaults = Config.__dataclass_fields__
    changes: Dict[str, Any] = {}
    env_options = dict(base.env_options) if base is not None else {}
    for arg in args:
        name, value = key_value(arg)
        if name.startswith(ENV_PREFIX) and name != "env_options":
            env_options[name[len(ENV_PREFIX):]] = _env_value(value)
            continue
        if name not in init_fields or name == "env_options":
            close = sorted(k.upper() for k in init_fields if k[:3] == name[:3])
            hint = f" (did you mean {', '.join(close)}?)" if close else ""
            raise ConfigError(f"{name.upper()} is not a config key{hint}; see docs/trainer.md for the list.")
        changes[name] = _convert(value, defaults[name].default, name)
    changes["env_options"] = tuple(sorted(env_options.items()))
    if base is not None:
        return base.replace(**changes)
    return Config(**changes)
