"""The bottom of the package: keys and errors. `ConfigError`, the one `KEY=value` parser of every
command line (train, sweep, eval, experiments), and the one-line message of an optional feature
whose package the core install leaves out. It imports nothing from `imap_jax` or `envs` (only
the standard library), so any module may import it; `imap_jax.config` re-exports all of it.

    key_value("Lr = 3e-4")                              # -> ("lr", "3e-4")
    split_keys(["RUN=runs/x", "LR=1"], ("run",))        # -> ({"run": "runs/x"}, ["LR=1"])
    missing_extra("TensorBoard logging", "tensorboardX")
"""
from __future__ import annotations

from typing import Dict, List, Sequence, Tuple

# the optional dependencies of pyproject.toml that the trainer's own features use
EXPERIMENTS_EXTRA = "experiments"   # tensorboardX, matplotlib, pillow, imageio, rliable


class ConfigError(ValueError):
    """A configuration value that cannot run; the message says what to change."""


def key_value(arg: str) -> Tuple[str, str]:
    """The one `KEY=value` parser of every command line: `"Lr = 3e-4"` -> `("lr", "3e-4")` (key
    lower-cased, both stripped). Raises ConfigError for an argument without `=`."""
    if "=" not in arg:
        raise ConfigError(f"argument {arg!r} is not KEY=value; write e.g. ENV=halfcheetah.")
    key, value = arg.split("=", 1)
    return key.strip().lower(), value.strip()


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
