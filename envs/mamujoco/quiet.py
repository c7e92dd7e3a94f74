"""Drop two kinds of harmless MuJoCo noise, keeping every other message.

- `from mujoco import mjx` prints "Failed to import warp: No module named 'warp'" and the same
  for `mujoco_warp` when the optional Warp backend is not installed (it is not used here). Only
  those two exact lines are dropped; any other output of the import, e.g. a Warp that is
  installed but fails to load, is printed as before.
- Compiling `half_cheetah.xml` warns that the `settotalmass` compiler attribute is deprecated.
  The model file is Gymnasium's, unchanged (the fidelity tests compare against it), and
  `mj_setTotalmass` + `mj_setConst` on the compiled model give the same arrays but a different
  `stat.meaninertia`, which scales the solver's tolerance; so the attribute stays and only this
  one warning is dropped. Other compiler warnings are printed as MuJoCo prints them.
"""
from __future__ import annotations

import contextlib
import io
import sys

import mujoco

MISSING_WARP_LINES = (
    "Failed to import warp: No module named 'warp'",
    "Failed to import mujoco_warp: No module named 'warp'",
)
DEPRECATED_TOTALMASS = "compiler attribute 'settotalmass' is deprecated"


def import_mjx():
    """`mujoco.mjx`, imported without the two 'Failed to import warp' lines."""
    captured = io.StringIO()
    with contextlib.redirect_stdout(captured):
        from mujoco import mjx
    for line in captured.getvalue().splitlines():
        if line.strip() and line.strip() not in MISSING_WARP_LINES:
            print(line)
    return mjx


def model_from_xml_path(path: str) -> mujoco.MjModel:
    """`mujoco.MjModel.from_xml_path` without the `settotalmass` deprecation warning."""
    messages = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(messages.append)
    try:
        model = mujoco.MjModel.from_xml_path(path)
    finally:
        mujoco.set_mju_user_warning(previous)
    pass_on(messages, previous)
    return model


def pass_on(messages, handler=None) -> None:
    """Hand every warning but the `settotalmass` one to `handler`, or print it as MuJoCo does."""
    for message in messages:
        if DEPRECATED_TOTALMASS not in message:
            if handler is not None:
                handler(message)
            else:
                print(f"WARNING: {message}", file=sys.stderr)
