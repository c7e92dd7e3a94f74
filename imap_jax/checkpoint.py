"""A run directory: its file names, its config.json, checkpoints with orbax (atomic writes, the
last K kept) and the exported actor.

    <run_dir>/config.json       the Config (`run_record`; read back with `config_of`)
    <run_dir>/metrics.jsonl     one line per iteration (the host loop, `imap_jax.host`)
    <run_dir>/tb/               TensorBoard scalars
    <run_dir>/checkpoints/<it>  the whole TrainState of every seed
    <run_dir>/actor.msgpack     the actor parameters alone (`imap_jax.load_policy`)

A checkpoint holds the whole carried training state (a pytree of arrays: parameters, optimiser
states, env states, buffers, keys) plus small JSON metadata (iteration, config), so that a
killed run continues exactly where it stopped. Orbax writes each step into a temporary
directory and renames it when complete, so a run killed mid-write leaves the previous
checkpoint intact.

    ckpt = Checkpointer(run_dir / "checkpoints", keep=3)
    ckpt.save(iteration, state, meta={"config": config.to_dict()})
    state, meta = ckpt.restore_latest(like=state)   # None if there is none
    # a run folder of older code: the same leaves grouped as it wrote them (train.older_layouts)
    state, meta = ckpt.restore_latest(like=state, older=older_layouts(state))
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import jax
import numpy as np
import orbax.checkpoint as ocp

from imap_jax.config import Config

META_NAME = "meta.json"
CKPT_DIR = "checkpoints"
TB_DIR = "tb"
METRICS_FILE = "metrics.jsonl"
CONFIG_FILE = "config.json"
ENV_PHYSICS_KEY = "env_physics"  # config.json: the physics backend the run used (MaMuJoCo)


class ResumeError(RuntimeError):
    """A run directory that cannot be resumed or read (no config or no checkpoint)."""


def read_jsonl(path: os.PathLike) -> List[Dict[str, Any]]:
    """The rows of a JSON-lines file of a run directory (`metrics.jsonl`, `eval.jsonl`), blank
    lines skipped. A last line that does not parse is dropped: the file of a running or killed run
    may end in a half-written line. A line that does not parse anywhere else raises ValueError
    naming the file and line."""
    lines = Path(path).read_text().splitlines()
    rows = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as e:
            if n == len(lines):
                break
            raise ValueError(f"{path}: line {n} is not JSON ({e.msg})") from None
    return rows


def run_record(config: Config, env) -> Dict[str, Any]:
    """config.json's contents: the Config, and what its defaults resolved to on this machine
    (`env_physics`: "native" or the MJX preset that `physics="auto"` picked)."""
    return {**config.to_dict(), ENV_PHYSICS_KEY: getattr(env, "physics", None)}


def config_of(run_dir: os.PathLike) -> Config:
    """The Config a run directory was started with (its config.json); a resumed run keeps the
    physics engine it began on. Raises `ResumeError` when there is no config.json."""
    path = Path(run_dir) / CONFIG_FILE
    if not path.exists():
        raise ResumeError(f"{run_dir} has no {CONFIG_FILE}; is it a run directory?")
    saved = json.loads(path.read_text())
    options = dict(saved.get("env_options", {}))
    if saved.get(ENV_PHYSICS_KEY) and "physics" not in options:
        options["physics"] = saved[ENV_PHYSICS_KEY]
    return Config.from_dict({**saved, "env_options": options})


class Checkpointer:
    """Saves and restores a pytree of arrays every few iterations, keeping the newest `keep`."""

    def __init__(self, directory: os.PathLike, keep: int = 3):
        if keep < 1:
            raise ValueError(f"keep must be >= 1 checkpoints, got {keep}")
        self.directory = Path(directory).absolute()
        self._manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(
                max_to_keep=keep, create=True, enable_async_checkpointing=False
            ),
        )

    def save(self, step: int, state: Any, meta: Optional[Dict[str, Any]] = None) -> None:
        """Write `state` (a pytree of arrays) and JSON-serialisable `meta` as checkpoint `step`."""
        host_state = jax.device_get(state)
        self._manager.save(
            int(step),
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(host_state),
                meta=ocp.args.JsonSave(dict(meta or {}, step=int(step))),
            ),
        )
        self._manager.wait_until_finished()

    def steps(self) -> Tuple[int, ...]:
        """Checkpointed steps on disk, oldest first."""
        return tuple(sorted(self._manager.all_steps()))

    def latest_step(self) -> Optional[int]:
        return self._manager.latest_step()

    def restore(self, step: int, like: Any, older: Sequence[Any] = ()) -> Tuple[Any, Dict[str, Any]]:
        """Restore checkpoint `step` into the structure, shapes and dtypes of `like`, or of the
        first of `older` (the same leaves grouped as older code wrote them, e.g.
        `train.older_layouts`) that matches; the state comes back in the structure it matched."""
        for layout in (like, *older):
            abstract = jax.tree_util.tree_map(
                lambda x: np.zeros(np.shape(x), np.asarray(x).dtype), jax.device_get(layout)
            )
            try:
                out = self._manager.restore(
                    int(step),
                    args=ocp.args.Composite(
                        state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()
                    ),
                )
            except ValueError as err:
                if "tree structures do not match" not in str(err):
                    raise
                continue
            return out["state"], dict(out["meta"])
        raise ResumeError(
            f"checkpoint {self.directory / str(step)} holds a state of another structure than "
            f"this code's (a TrainState field added or removed since it was written); resume it "
            f"with the code that wrote it")

    def restore_latest(self, like: Any, older: Sequence[Any] = ()) -> Optional[Tuple[Any, Dict[str, Any]]]:
        """The newest checkpoint as `(state, meta)`, or None when the directory has none."""
        step = self.latest_step()
        if step is None:
            return None
        return self.restore(step, like, older)

    def close(self) -> None:
        self._manager.close()


def write_json_atomic(path: os.PathLike, obj: Any) -> None:
    """Write JSON to `path` through a temporary file and a rename (never a half-written file)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=_jsonable))
    os.replace(tmp, path)


def _jsonable(x: Any) -> Any:
    if isinstance(x, (np.generic,)):
        return x.item()
    if isinstance(x, (np.ndarray, jax.Array)):
        return np.asarray(x).tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"cannot write {type(x).__name__} as JSON")


# -- the exported actor: what `imap_jax.load_policy` reads ----------------------------------------

ACTOR_FILE = "actor.msgpack"


def save_actor(run_dir: os.PathLike, actor_params: Any, iteration: int) -> Path:
    """Write the actor parameters of every seed (leading seed axis) to `<run_dir>/actor.msgpack`
    atomically, with the iteration they come from; returns the path. A few hundred KB for the
    MaMuJoCo MLP, against the whole TrainState (critic, optimisers, reward model, buffers) of a
    checkpoint."""
    from flax import serialization

    path = Path(run_dir) / ACTOR_FILE
    params = jax.tree_util.tree_map(np.asarray, jax.device_get(actor_params))
    blob = serialization.msgpack_serialize({"iteration": int(iteration), "params": params})
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(blob)
    os.replace(tmp, path)
    return path


def load_actor(run_dir: os.PathLike) -> Tuple[Any, int]:
    """`-> (actor params with a leading seed axis, iteration)` from `<run_dir>/actor.msgpack`."""
    from flax import serialization

    blob = serialization.msgpack_restore((Path(run_dir) / ACTOR_FILE).read_bytes())
    return blob["params"], int(blob["iteration"])
