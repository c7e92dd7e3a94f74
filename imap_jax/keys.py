"""The bottom of the package: keys and errors. `ConfigError`, `Section` (the base of the settings
sections each stage keeps beside its code), the one `KEY=value` parser of every command line
(train, sweep, eval, experiments), and the one-line message of an optional feature whose package
the core install leaves out. It imports nothing from `imap_jax` or `envs` (only the standard
library), so any module may import it; `imap_jax.config` re-exports all of it.

    key_value("Lr = 3e-4")                              # -> ("lr", "3e-4")
    split_keys(["RUN=runs/x", "LR=1"], ("run",))        # -> ({"run": "runs/x"}, ["LR=1"])
    missing_extra("TensorBoard logging", "tensorboardX")
    ppo.PPOSettings.of(config)                          # -> the PPO keys of a Config, nothing else
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Sequence, Tuple

# the optional dependencies of pyproject.toml that the trainer's own features use
EXPERIMENTS_EXTRA = "experiments"   # tensorboardX, matplotlib, pillow, imageio, rliable


class ConfigError(ValueError):
    """A configuration value that cannot run; the message says what to change."""


def need(ok: bool, message: str) -> None:
    """Raise `ConfigError(message)` unless `ok` (the one form of every settings check)."""
    if not ok:
        raise ConfigError(message)


@dataclass(frozen=True)
class Section:
    """A stage's settings: the keys it reads, their defaults, and the checks of those keys alone.

    Each stage defines one beside its code (`ppo.PPOSettings`, `networks.NetworkSettings`,
    `reward_model.RewardModelSettings`, `preferences.PreferenceSettings`,
    `judges.settings.JudgeSettings`); `imap_jax.config.Config` inherits every section's fields, so
    the keys stay one flat `KEY=value` namespace (CLI, config.json, `Config.replace`), and gives each
    stage its section (`of`), which holds that stage's keys and nothing else."""

    @classmethod
    def of(cls, config) -> "Section":
        """This section's keys as `config` (a Config, or any object with these attributes) holds
        them; no checks here (the Config ran `check` when it was built, and a sweep's traced values
        pass through unchanged)."""
        return cls(**{f.name: getattr(config, f.name) for f in dataclasses.fields(cls) if f.init})

    def check(self) -> None:
        """Raise ConfigError, one sentence naming the key, for a value of this section that cannot
        run (values only; checks across sections are the Config's)."""


def key_value(arg: str) -> Tuple[str, str]:
    """The one `KEY=value` parser of every command line: `"Lr = 3e-4"` -> `("lr", "3e-4")` (key
    lower-cased, both stripped). Raises ConfigError for an argument without `=`."""
    if "=" not in arg:
        raise ConfigError(f"argument {arg!r} is not KEY=value; write e.g. ENV=halfcheetah.")
    key, value = arg.split("=", 1)
    return key.strip().lower(), value.strip()


def convert(text: str, hint: str, default: Any, name: str, example: Optional[Any] = None) -> Any:
    """Parse a key's `text` into the type its field's annotation `hint` names ("Optional[int]",
    "bool", "float", "str", ...; `none` -> None for an Optional); a bad value raises ConfigError
    with an example: `default`, or `example` for a field whose default is None."""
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
        if default is None:   # e.g. a per-family default: show a number, and how to ask for the default
            raise ConfigError(f"{name.upper()}={text} is not a number; give e.g. {name.upper()}={example}, "
                              f"or {name.upper()}=none for the default.") from None
        raise ConfigError(f"{name.upper()}={text} is not a number; give e.g. {name.upper()}={default}.") from None
    return text.strip()


def split_keys(args: Sequence[str], keys: Sequence[str]) -> Tuple[Dict[str, str], List[str]]:
    """Pull the `KEY=value` arguments whose key (any case) is one of `keys` out of `args`:
    `-> ({key: value}, the other arguments unchanged)`; a later value wins."""
    own: Dict[str, str] = {}
    rest: List[str] = []
    for arg in args:
        name, value = key_value(arg)
        if name in keys:
            own[name] = value
        else:
            rest.append(arg)
    return own, rest


def missing_extra(feature: str, package: str, extra: str = EXPERIMENTS_EXTRA) -> str:
    """One line for an optional feature whose package is not installed, naming the extra that
    brings it: `"TensorBoard logging needs tensorboardX: pip install -e '.[experiments]'"`."""
    return f"{feature} needs {package}, which the core install leaves out: pip install -e '.[{extra}]'"
