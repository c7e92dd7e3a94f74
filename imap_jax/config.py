"""One frozen, validated run configuration; `KEY=value` overrides from the command line (the
one `KEY=value` parser, `key_value`, serves every command: train, sweep, eval, experiments; it and
`ConfigError` live in the bottom module `imap_jax.keys` and are re-exported here).

    cfg = parse_overrides(["ENV=halfcheetah", "ALGO=imap", "SEEDS=5"])   # -> Config
    cfg.num_iterations, cfg.batch_size, cfg.num_minibatches               # derived, computed once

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
import os
from dataclasses import dataclass, field
from typing import Any, Dict, Optional, Sequence, Tuple

import envs
from envs.core import OptionError, UnknownOptionError
# ConfigError and the KEY=value parser live in the bottom module imap_jax.keys; imported from here too
from imap_jax.keys import ConfigError, key_value, split_keys  # noqa: F401

COMBAT_FAMILY = "envs.combat"
ENV_PREFIX = "env_"

# Appendix C: per-family defaults for fields left at None.
FAMILY_DEFAULTS: Dict[str, Dict[str, Any]] = {
    "continuous": {"lr": 3e-4, "minibatch_size": 512, "hidden": 256},
    "combat": {"lr": 5e-4, "minibatch_size": 256, "hidden": 128},
}


# ADV_NORM was a boolean; old configs (true/false) still load
ADV_NORM_ALIASES = {"true": "joint", "false": "none", "1": "joint", "0": "none"}
ADV_NORM_MODES = ("joint", "per_agent", "none")


@dataclass(frozen=True)
class Config:
    """Every knob of a run. CLI keys are the field names in any case (`TOTAL_STEPS=1e6`)."""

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
    # PPO (Appendix C)
    lr: Optional[float] = None
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    value_clip: float = 0.2
    ent_coef: float = 0.01
    value_coef: float = 1.0
    epochs: int = 10
    minibatch_size: Optional[int] = None
    max_grad_norm: float = 10.0
    adv_norm: str = "joint"     # joint (one mean/std over agents) | per_agent | none; true/false = joint/none
    value_norm: bool = True
    # networks
    actor: str = "mlp"
    hidden: Optional[int] = None
    gru_hidden: int = 128  # ACTOR=gru: the GRU's hidden-state width (the paper's 128)
    rnn_chunk: int = 0     # ACTOR=gru: PPO replays chunks of this many steps from the rollout's stored hidden states (MAPPO's data_chunk_length); 0 = whole rollouts per env
    share_params: bool = True
    log_std_init: float = -0.5
    # IPL reward model
    rm_lr: float = 3e-4
    rm_hidden: int = 128  # not in the paper; 256 costs ~3x the update time on CPU (docs/trainer.md)
    rm_steps: int = 4
    rm_pairs: int = 8
    rm_tau: float = 0.005       # Polyak rate of the reward model's target q/v (XQL); 1 = Algorithm 1 literal
    rm_input_norm: bool = True  # LayerNorm on q_i / v_i inputs (not in the paper)
    rm_out_scale: float = 0.01  # q_i / v_i output-layer init scale: implicit rewards start near 0
    rm_v_data: str = "rollout"  # V-step data: "rollout" (collected transitions D, the paper) | "pairs"
    rm_warmup: int = 0          # PPO reads the env's sparse reward until the reward model has been trained
    #                             on this many labelled pairs (per seed); 0 = off, Algorithm 1 as written
    #                             (not in the paper; docs/trainer.md, "Before the first preference")
    beta: float = 2.0
    awbc_beta: Optional[float] = None  # Online-IPL's AWBC weight temperature; None = BETA (the paper's one beta)
    awbc_norm: bool = False     # Online-IPL: Q_tot - V_tot over its rollout-batch std before the temperature
    chi2_coef: float = 0.5
    local_chi2_coef: float = 0.0
    ev_clip: float = 7.0
    mixer: str = "linear"
    mixer_eps: float = 0.01
    local_delta: str = "exact"
    buffer_episodes: Optional[int] = None
    tape_len: Optional[int] = None
    # preferences
    pref_buffer: int = 0        # preference buffer P capacity in pairs (Algorithm 1); 0 = fresh pairs only
    #                             (0 by default: P trained worse in a short check, docs/trainer.md)
    pref_new: str = "recent"    # P's new pairs: recent (any two usable episodes, as without P) | fresh (one of this rollout)
    pref_labels: int = 0        # new pairs labelled per iteration, at most (the first usable ones); 0 = all RM_STEPS*RM_PAIRS
    pref_gamma: Optional[float] = None  # discount of the BT logit's sum; None = GAMMA (the paper), 1 = plain sum
    stagger: bool = False       # random warm-up steps per env at init: episode phases decorrelated
    judge: str = "rule"
    ties: str = "drop"
    split_update: bool = False
    # JUDGE=llm (imap_jax/judges/llm.py): a key left at None takes the environment variable of the
    # same name, else the judge's default, here, once; config.json keeps it, so RESUME asks the same judge
    llm_url: Optional[str] = None          # OpenAI-compatible server, e.g. http://127.0.0.1:8000
    llm_model: Optional[str] = None        # the model name it serves (part of the cache key)
    llm_cache: Optional[str] = None        # answer cache (JSON lines); default <OUT_DIR>/llm_judge_cache.jsonl; off: in memory
    llm_concurrency: Optional[int] = None  # requests in flight (default 8)
    llm_timeout_s: Optional[float] = None  # per request (default 30)
    llm_form: Optional[str] = None         # prompt form (llm_forms.FORMS); default follows the model: rating for Gemma 3 270M, else chat
    # host loop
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
        self._fill_llm_settings(set_)
        self._validate()
        set_("num_minibatches", self.batch_size // self.minibatch_size)
        set_("num_iterations", self.total_steps // self.batch_size)

    def _validate(self) -> None:
        from imap_jax import algorithms  # registries, imported late (cycle-free)
        from imap_jax.judges import registry

        def need(ok: bool, message: str):
            if not ok:
                raise ConfigError(message)

        need(self.algo in algorithms.VARIANTS,
             f"ALGO={self.algo} is unknown; choose one of {', '.join(sorted(algorithms.VARIANTS))}.")
        need(self.judge in registry.judge_names(),
             f"JUDGE={self.judge} is unknown; choose one of {', '.join(registry.judge_names())}.")
        for key in ("seeds", "num_envs", "rollout_len", "epochs", "minibatch_size", "hidden",
                    "gru_hidden", "rm_hidden", "rm_steps", "rm_pairs", "chunk_iters", "ckpt_every",
                    "ckpt_keep"):
            need(getattr(self, key) >= 1, f"{key.upper()}={getattr(self, key)} must be at least 1.")
        for key in ("lr", "rm_lr", "rm_out_scale", "clip_eps", "beta", "max_grad_norm", "mixer_eps", "ev_clip",
                    "loss_limit"):
            need(getattr(self, key) > 0, f"{key.upper()}={getattr(self, key)} must be positive.")
        for key in ("ent_coef", "value_coef", "chi2_coef", "local_chi2_coef", "value_clip"):
            need(getattr(self, key) >= 0, f"{key.upper()}={getattr(self, key)} must be >= 0.")
        need(self.rm_v_data in ("pairs", "rollout"),
             f"RM_V_DATA={self.rm_v_data} is unknown; choose pairs or rollout.")
        need(self.rm_v_data != "rollout" or self.batch_size >= self.rm_steps,
             f"RM_V_DATA=rollout splits the NUM_ENVS*ROLLOUT_LEN={self.batch_size} collected steps into "
             f"RM_STEPS={self.rm_steps} V-step minibatches; lower RM_STEPS to at most {self.batch_size}.")
        need(self.rm_warmup >= 0, f"RM_WARMUP={self.rm_warmup} must be >= 0 (0 = off).")
        need(0.0 < self.rm_tau <= 1.0, f"RM_TAU={self.rm_tau} must be in (0, 1] (1 = no target networks).")
        need(0.0 <= self.gamma < 1.0, f"GAMMA={self.gamma} must be in [0, 1).")
        need(0.0 <= self.gae_lambda <= 1.0, f"GAE_LAMBDA={self.gae_lambda} must be in [0, 1].")
        need(self.batch_size % self.minibatch_size == 0,
             f"MINIBATCH_SIZE={self.minibatch_size} does not divide the batch "
             f"NUM_ENVS*ROLLOUT_LEN={self.batch_size}; pick a divisor of {self.batch_size}.")
        need(self.total_steps >= self.batch_size,
             f"TOTAL_STEPS={self.total_steps} is below one iteration ({self.batch_size} steps); "
             f"raise it or lower NUM_ENVS*ROLLOUT_LEN.")
        need(self.actor in ("mlp", "gru"), f"ACTOR={self.actor} is unknown; choose mlp or gru.")
        need(self.rnn_chunk >= 0, f"RNN_CHUNK={self.rnn_chunk} must be >= 0 (0 = replay whole rollouts).")
        need(self.rnn_chunk == 0 or self.actor == "gru",
             f"RNN_CHUNK={self.rnn_chunk} sets the recurrent actor's replay chunks; it needs ACTOR=gru.")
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
        need(self.mixer in ("linear", "hyper"), f"MIXER={self.mixer} is unknown; choose linear or hyper.")
        need(self.local_delta in ("exact", "paper"),
             f"LOCAL_DELTA={self.local_delta} is unknown; choose exact or paper.")
        need(self.ties in ("drop", "half"), f"TIES={self.ties} is unknown; choose drop or half.")
        self._check_env_options()
        awbc_set = self.awbc_beta is not None or self.awbc_norm
        need(not awbc_set or algorithms.VARIANTS[self.algo].policy_loss == "awbc",
             f"AWBC_BETA / AWBC_NORM set the advantage-weighted BC of Online-IPL; ALGO={self.algo} has no "
             f"such loss (use ALGO=online_ipl, or leave them unset).")
        need(self.awbc_beta is None or self.awbc_beta > 0, f"AWBC_BETA={self.awbc_beta} must be positive.")
        need(self.pref_new in ("recent", "fresh"), f"PREF_NEW={self.pref_new} is unknown; choose recent or fresh.")
        need(self.adv_norm in ADV_NORM_MODES,
             f"ADV_NORM={self.adv_norm} is unknown; choose {', '.join(ADV_NORM_MODES)}.")
        need(self.pref_gamma is None or 0.0 < self.pref_gamma <= 1.0,
             f"PREF_GAMMA={self.pref_gamma} must be in (0, 1] (1 = undiscounted BT logit).")
        new_pairs = self.rm_steps * self.rm_pairs
        need(self.pref_buffer >= 0, f"PREF_BUFFER={self.pref_buffer} must be >= 0 (0 = off).")
        need(0 <= self.pref_labels <= new_pairs,
             f"PREF_LABELS={self.pref_labels} must be between 0 (every drawn pair) and the "
             f"RM_STEPS*RM_PAIRS={new_pairs} pairs drawn per iteration.")
        need(self.pref_buffer == 0 or self.pref_buffer >= new_pairs,
             f"PREF_BUFFER={self.pref_buffer} is smaller than the RM_STEPS*RM_PAIRS={new_pairs} pairs "
             f"labelled per iteration; set PREF_BUFFER=0 (off) or at least {new_pairs}.")
        for size_key in ("buffer_episodes", "tape_len"):
            value = getattr(self, size_key)
            need(value is None or value >= 2, f"{size_key.upper()}={value} must be at least 2.")

    def _check_env_options(self) -> None:
        """Every `ENV_*` key against the env family's options (`envs.check_options`: names, types,
        ranges), here, before a run folder exists or anything is built; one sentence naming the key."""
        from imap_jax import algorithms

        if "reward" in self.env_kwargs:   # train.Trainer builds the env with the reward ALGO needs
            raise ConfigError(f"ENV_REWARD={_shown(self.env_kwargs['reward'])} cannot be set: ALGO={self.algo} "
                              f"trains on the env's {algorithms.VARIANTS[self.algo].env_reward} reward "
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

    def _fill_llm_settings(self, set_) -> None:
        """JUDGE=llm: each LLM_* key left at None takes `$LLM_*`, else the judge's default
        (`llm.SETTINGS`); then every LLM_* key set is checked, whatever the judge."""
        if self.judge == "llm":
            from imap_jax.judges import llm

            for key, (variable, default) in llm.SETTINGS.items():
                text = os.environ.get(variable, "").strip()
                if getattr(self, key) is None:
                    try:
                        value = _convert(text, default, key) if text else None
                    except ConfigError as err:
                        raise ConfigError(f"the environment variable {err}") from None
                    set_(key, default if value is None else value)
            if self.llm_cache is None:
                set_("llm_cache", os.path.join(self.out_dir, llm.CACHE_FILE))
            if self.llm_form is None:   # the model's measured best (a config.json from before the key too)
                from imap_jax.judges.llm_forms import default_form

                set_("llm_form", default_form(self.llm_model))
        if self.llm_form is not None:   # the judges' own lookup, its error as one config line
            from imap_jax.judges.llm_forms import get_form

            try:
                get_form(self.llm_form)
            except ValueError as err:
                raise ConfigError(f"LLM_FORM={self.llm_form} is unknown: {err}.") from None
        for key, ok, rule in (
                ("llm_url", lambda v: v.startswith(("http://", "https://")), "must start with http:// or https://"),
                ("llm_model", bool, "must name a model"),
                ("llm_cache", bool, "must be a file path"),
                ("llm_concurrency", lambda v: v >= 1, "must be at least 1"),
                ("llm_timeout_s", lambda v: v > 0, "must be positive")):
            value = getattr(self, key)
            if value is not None and not ok(value):
                raise ConfigError(f"{key.upper()}={value} {rule}.")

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
    hint = str(hints[name])
    lowered = text.strip().lower()
    if lowered in ("none", "null", "") and "Optional" in hint:
        return None
    if "bool" in hint:
        if lowered in ("1", "true", "yes", "on"):
            return True
        if lowered in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"{name.upper()}={text} is not a boolean; use true or false.")
    try:
        if "int" in hint:
            number = float(text)  # accepts 1e6
            if number != int(number):
                raise ValueError
            return int(number)
        if "float" in hint:
            return float(text)
    except ValueError:
        if default is None:   # a per-family default: show a number, and how to ask for the default
            example = FAMILY_DEFAULTS["continuous"].get(name, 128)
            raise ConfigError(f"{name.upper()}={text} is not a number; give e.g. {name.upper()}={example}, "
                              f"or {name.upper()}=none for the default.") from None
        raise ConfigError(f"{name.upper()}={text} is not a number; give e.g. {name.upper()}={default}.") from None
    return text.strip()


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
