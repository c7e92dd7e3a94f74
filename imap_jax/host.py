"""The host loop you can trust: chunks, host labels, checkpoints, resume, the NaN stop, JSON
lines and TensorBoard (optional: without tensorboardX, the core install, one note and no tb/).
(The compiled side is `imap_jax.train`; the command line `imap_jax.cli`.)

    summary = run(config, run_dir)                 # a fresh run
    summary = run(config_of(run_dir), run_dir, resume=True)   # continue a killed run

What it adds to the compiled training pieces of `imap_jax.train`:

- The runner (`Runner`): the Trainer's pieces jitted and vmapped over seeds; an iteration is
  one compiled chunk, or with a host judge (JUDGE=llm, SPLIT_UPDATE=true) collect -> the judge
  on the host (`_host_labels`, numpy) -> learn, with the judge's counters in the metrics.
- Checkpoints (`imap_jax.checkpoint`, orbax): chunks end on multiples of `CKPT_EVERY` iterations
  and at the end of the run; each such boundary saves the whole carried `TrainState` of every
  seed atomically into `<run_dir>/checkpoints/<iteration>`, keeping the newest `CKPT_KEEP`, and
  the actor parameters alone into `<run_dir>/actor.msgpack` (what `imap_jax.load_policy` reads).
- Resume: the newest checkpoint is restored into the state's structure, `metrics.jsonl` is cut
  back to the checkpointed iteration (lines written after it are recomputed, never duplicated)
  and appended to; TensorBoard purges events past it. 2 + 2 iterations with a restart in
  between give bitwise the same parameters as 4 straight (tests/imap_jax/test_checkpoint_resume.py).
- NaN stop: the guard inside the compiled iteration (`train.Trainer.learn`) rejects an update
  whose losses are non-finite or above `LOSS_LIMIT` in magnitude, or whose new parameters are
  non-finite (the learned state stays the last good one), and reports `finite = 0`. The host
  loop then stops with `NonFiniteLoss` naming the iteration, the seed and the offending losses;
  no checkpoint is written after it, so the newest one on disk is the last good one.
- Sharding: the seed axis of the state lives on a `jax.sharding` mesh over this process's
  devices (`imap_jax.parallel`), so `SEEDS=N` splits over GPUs unchanged; one device is plain
  vmap. Several processes (`jax.distributed.initialize`, `imap_jax.parallel.initialize`): the
  mesh spans every process's devices, each process computes only its own seeds, the per-seed
  metrics and, at a checkpoint, the state are gathered to every process (`fetch`, a collective),
  and only process 0 writes the run directory's files (orbax writes the checkpoints with every
  process taking part). docs/runs.md, "Seeds across devices, and across hosts".
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional

import jax
import jax.numpy as jnp
import numpy as np

from imap_jax import parallel, preferences
from imap_jax.checkpoint import (  # noqa: F401  (config_of, ResumeError: this module's API too)
    CKPT_DIR, CONFIG_FILE, METRICS_FILE, TB_DIR, Checkpointer, ResumeError, config_of, read_jsonl,
    run_record, save_actor, write_json_atomic,
)
from imap_jax.config import Config, ConfigError
from imap_jax.judges.llm import SUMMED_STATS
from imap_jax.keys import missing_extra
from imap_jax.train import FINITE_KEY, LOSS_MARK, RETURN_KEY, Trainer, TrainState, older_layouts


def _to_json(value):
    value = float(value)
    return None if math.isnan(value) else value


def run_dir_for(config: Config) -> Path:
    stamp = time.strftime("%Y%m%d_%H%M%S", time.gmtime())
    return Path(config.out_dir) / f"{config.env}_{config.algo}_{stamp}"


class NonFiniteLoss(RuntimeError):
    """Raised by the host loop when an iteration's loss is NaN/inf or exploded."""


# -- the runner: compiled, vmapped-over-seeds iterations, host labels between collect and learn --

def _host_labels(trainer: Trainer, state: TrainState, pairs):
    """Run the host judge on every pair of every seed (numpy in, numpy out)."""
    index = state.rollout.index
    feats_a, feats_b, ret_a, ret_b = jax.device_get(jax.vmap(preferences.pair_inputs)(index, pairs))
    shape = ret_a.shape
    flat = lambda x: np.asarray(x).reshape((-1,) + x.shape[len(shape):])  # noqa: E731
    inputs = [flat(x) for x in (feats_a, feats_b, ret_a, ret_b)]
    asked = trainer.prefs.to_label(pairs)   # with P or PREF_LABELS only the usable pairs go to the judge
    if asked is not None:
        keep = np.asarray(jax.device_get(asked)).reshape(-1)
        p, valid = np.full(keep.shape, 0.5, np.float32), np.zeros(keep.shape, bool)
        if keep.any():
            p_kept, valid_kept = _judge_call(trainer, [x[keep] for x in inputs])
            p[keep], valid[keep] = np.asarray(p_kept, np.float32), np.asarray(valid_kept, bool)
    else:
        p, valid = _judge_call(trainer, inputs)
    return (jnp.asarray(np.asarray(p, np.float32).reshape(shape)),
            jnp.asarray(np.asarray(valid, bool).reshape(shape)))


def _judge_call(trainer: Trainer, inputs):
    """The host judge (numpy) or an in-jit judge vmapped, on flat `(feats_a, feats_b, ret_a, ret_b)`."""
    if trainer.judge.host:
        return trainer.judge.fn(*inputs)
    return jax.vmap(trainer.judge.fn)(*inputs)


def host_judge_metrics(judge, num_seeds: int) -> Dict[str, jax.Array]:
    """The host judge's counters of its last call (e.g. `judge/fallbacks`), as `[num_seeds]`
    arrays beside the iteration's metrics; empty for judges that keep none (`log_metrics`)."""
    log = getattr(judge.fn, "log_metrics", None)
    if log is None:
        return {}
    return {name: jnp.full((num_seeds,), value, jnp.float32) for name, value in log().items()}


class Runner:
    """The compiled, vmapped-over-seeds pieces of `train.Trainer` for the host loop; every
    iteration is guarded inside jit (`Trainer.learn`), on both paths of `run_iterations`."""

    def __init__(self, config: Config):
        self.config = config
        self.trainer = Trainer(config)
        t = self.trainer
        self.init = jax.jit(jax.vmap(t.init))
        self._chunks = {}
        self.collect = jax.jit(jax.vmap(t.collect), donate_argnums=0)
        self.learn = jax.jit(jax.vmap(t.learn), donate_argnums=0)

    def keys(self):
        return jax.random.split(jax.random.PRNGKey(self.config.seed), self.config.seeds)

    def run_iterations(self, state, n: int):
        """Advance every seed by `n` iterations: one compiled chunk, or (a host judge: JUDGE=llm,
        SPLIT_UPDATE=true) n rounds of collect -> host labels -> learn.
        `-> (state, metrics dict of [seeds, n])`."""
        t = self.trainer
        if not t.host_judge:
            if n not in self._chunks:
                self._chunks[n] = jax.jit(jax.vmap(lambda s: t.chunk(s, n)), donate_argnums=0)
            return self._chunks[n](state)
        history = []
        for _ in range(n):
            state, traj, pairs = self.collect(state)
            p, valid = _host_labels(t, state, pairs)
            state, metrics = self.learn(state, traj, pairs, p, valid)
            history.append(dict(metrics, **host_judge_metrics(t.judge, self.config.seeds)))
        return state, jax.tree_util.tree_map(lambda *xs: jnp.stack(xs, axis=1), *history)


# -- metrics lines, the bad-update message, TensorBoard, chunks -----------------------------------

def _read_rows(path: Path, upto: int) -> List[Dict[str, Any]]:
    """metrics.jsonl rows with iteration <= upto (a torn last line is dropped)."""
    if not path.exists():
        return []
    return [row for row in read_jsonl(path) if row.get("iteration", 0) <= upto]


def _rewrite_rows(path: Path, rows: List[Dict[str, Any]]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in rows))
    tmp.replace(path)


# metrics also written per seed (`<name>_per_seed`), where present: a seed that collapses while the
# others learn shows in its own return, policy entropy and labelled-pair count
PER_SEED_KEYS = (RETURN_KEY, "ppo/entropy", "rm/valid_pairs", "rm/ready", "policy/mean_sat", "awbc/weight_mean")


def _row(metrics: Dict[str, np.ndarray], j: int, it: int, steps_per_iter: int, time_s: float):
    """One metrics.jsonl row: seed means of iteration column `j`, plus `PER_SEED_KEYS` per seed."""
    row = {"iteration": it, "env_steps": it * steps_per_iter, "time_s": round(time_s, 2)}
    for name, arr in metrics.items():
        col = np.asarray(arr[:, j], np.float64)
        row[name] = _to_json(np.nanmean(col)) if np.any(~np.isnan(col)) else None
    for name in PER_SEED_KEYS:
        if name in metrics:
            row[name + "_per_seed"] = [_to_json(x) for x in metrics[name][:, j]]
    return row


FIT_LINES = 20   # label_totals' rm/pref_acc: the mean of the first and of the last this many


def label_totals(rows: List[Dict[str, Any]]) -> Optional[Dict[str, Any]]:
    """What a run's preference labels came to, from its metrics.jsonl rows (`summary.json`'s
    `labels`, `python -m imap_jax labels RUN=<run dir>`); None for a run without a reward model.

    Per seed (lists over seeds): `valid_pairs_mean` (mean of `rm/valid_pairs`, the labelled pairs
    of an iteration's reward-model update), `first_labelled_iteration` / `_env_steps` (None: no
    pair was ever labelled, the model followed its initialisation). Seed means: `pref_acc_first`
    / `pref_acc_last` (mean `rm/pref_acc` over the first / last `FIT_LINES` rows with labels).
    With a host judge (`judge/*` counters, JUDGE=llm; they count all seeds' pairs together):
    `judge` = the sums of `judge/<name>` over the rows for the judge's `llm.SUMMED_STATS`, `pairs` = llm_labels + fallbacks
    (every pair asked), `fallback_rate` = fallbacks / pairs (fallbacks are the pairs given the
    rule label: failed requests and, under the paper's rule, the model's "similar" answers, which
    `ties` counts), `latency_median_s` (median of `judge/latency_mean_s` over the rows that
    answered a request), `cache_hit_rate` (mean over rows).
    """
    if not any("rm/valid_pairs" in r for r in rows):
        return None
    per_seed = [r.get("rm/valid_pairs_per_seed") or [r.get("rm/valid_pairs") or 0.0] for r in rows]
    seeds = max(len(v) for v in per_seed)
    firsts = [next((r for r, v in zip(rows, per_seed) if s < len(v) and (v[s] or 0) > 0), None)
              for s in range(seeds)]
    labelled = [r for r in rows if (r.get("rm/valid_pairs") or 0) > 0 and r.get("rm/pref_acc") is not None]
    mean = lambda xs: float(np.mean(xs)) if len(xs) else None
    out: Dict[str, Any] = {
        "iterations": len(rows),
        "valid_pairs_mean": [mean([v[s] or 0.0 for v in per_seed if s < len(v)]) for s in range(seeds)],
        "first_labelled_iteration": [f["iteration"] if f else None for f in firsts],
        "first_labelled_env_steps": [f["env_steps"] if f else None for f in firsts],
        "pref_acc_first": mean([r["rm/pref_acc"] for r in labelled[:FIT_LINES]]),
        "pref_acc_last": mean([r["rm/pref_acc"] for r in labelled[-FIT_LINES:]]),
    }
    if any("judge/llm_labels" in r for r in rows):
        judge = {k: float(sum(r.get("judge/" + k) or 0.0 for r in rows)) for k in SUMMED_STATS}
        judge["pairs"] = judge["llm_labels"] + judge["fallbacks"]
        judge["fallback_rate"] = judge["fallbacks"] / max(judge["pairs"], 1.0)
        latencies = [r["judge/latency_mean_s"] for r in rows if (r.get("judge/latency_mean_s") or 0) > 0]
        judge["latency_median_s"] = float(np.median(latencies)) if latencies else None
        judge["cache_hit_rate"] = mean([r.get("judge/cache_hit_rate") or 0.0 for r in rows])
        out["judge"] = judge
    return out


def _bad_update_message(metrics, j: int, it: int, limit: float, ckpt: Checkpointer) -> str:
    bad_seeds = [int(s) for s in np.nonzero(metrics[FINITE_KEY][:, j] < 0.5)[0]]
    s = bad_seeds[0]
    losses = {k: float(v[s, j]) for k, v in metrics.items() if LOSS_MARK in k}
    offending = {k: v for k, v in losses.items() if not np.isfinite(v) or abs(v) > limit}
    shown = offending or losses
    last = ckpt.latest_step()
    where = f"{ckpt.directory / str(last)}" if last is not None else "none written yet"
    what = ", ".join(f"{k}={v:.4g}" for k, v in shown.items())
    extra = "" if offending else " (the losses are finite: the new parameters were not)"
    return (f"non-finite or exploding loss at iteration {it} (seeds {bad_seeds}): {what}{extra}; "
            f"limit |loss| <= {limit:g}. The update was not applied and the run stopped; "
            f"last good checkpoint: {where}.")


class _TensorBoard:
    """Scalars to `<run_dir>/tb` (tensorboardX), one point per iteration at its env-step count.
    Optional: without tensorboardX (the core install) it says so in one line and writes nothing;
    metrics.jsonl holds the same scalars."""

    def __init__(self, directory: Path, purge_step: Optional[int], enabled: bool = True):
        self.writer = None
        if not enabled:   # a process other than 0 of a multi-process run
            return
        try:
            from tensorboardX import SummaryWriter
        except ImportError:
            print(f"note: {missing_extra('TensorBoard logging', 'tensorboardX')}; skipped "
                  f"(metrics.jsonl has every scalar).", file=sys.stderr)
            self.writer = None
            return
        self.writer = SummaryWriter(str(directory), purge_step=purge_step)

    def write(self, row: Dict[str, Any]) -> None:
        if self.writer is None:
            return
        step = row["env_steps"]
        for name, value in row.items():
            if isinstance(value, (int, float)) and name not in ("iteration", "env_steps"):
                self.writer.add_scalar(name, value, step)

    def close(self) -> None:
        if self.writer is None:
            return
        self.writer.flush()
        self.writer.close()


def chunk_length(config: Config, done: int) -> int:
    """Iterations of the next chunk: at most CHUNK_ITERS, ending on a CKPT_EVERY boundary."""
    to_ckpt = config.ckpt_every - done % config.ckpt_every
    return min(config.chunk_iters, config.num_iterations - done, to_ckpt)


def chunks(runner, state, done: int = 0):
    """The one chunk driver of `run` and `imap_jax.sweep.run`: from iteration `done` to the
    config's NUM_ITERATIONS, one compiled call of `runner.run_iterations` per chunk of
    `chunk_length` iterations. Yields `(state, metrics, done, n)` after each chunk: the new state,
    its metrics (still on the device; leaves `[seeds, n]`), the iterations done before the chunk
    and the chunk's length."""
    config = runner.config
    while done < config.num_iterations:
        n = chunk_length(config, done)
        state, metrics = runner.run_iterations(state, n)
        yield state, metrics, done, n
        done += n


def default_mesh(num_seeds: int):
    """A seed mesh over this process's devices: all of them when they divide `num_seeds`,
    else the largest count that does (e.g. SEEDS=1 uses one device). With several processes,
    every device of every process (`run` then needs `num_seeds` to be a multiple of their count)."""
    if jax.process_count() > 1:
        return parallel.seed_mesh(jax.devices())
    devices = jax.local_devices()
    return parallel.seed_mesh(devices[:math.gcd(num_seeds, len(devices))])


def fetch(tree):
    """`jax.device_get`, also of arrays sharded over several processes: those are gathered to
    every process first (`process_allgather`, a collective every process must call)."""
    leaves = jax.tree_util.tree_leaves(tree)
    if all(not isinstance(x, jax.Array) or x.is_fully_addressable for x in leaves):
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


def _shared_run_dir(config: Config) -> Path:
    """`run_dir_for(config)` with process 0's clock, so every process names the same folder."""
    if jax.process_count() == 1:
        return run_dir_for(config)
    from jax.experimental import multihost_utils

    now = int(multihost_utils.broadcast_one_to_all(np.int64(time.time())))
    stamp = time.strftime("%Y%m%d_%H%M%S", time.gmtime(now))
    return Path(config.out_dir) / f"{config.env}_{config.algo}_{stamp}"


def _place(state, sharding):
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, sharding), state)


def run(config: Config, run_dir: Optional[Path] = None, progress: bool = True, resume: bool = False,
        on_chunk: Optional[Callable[[Any, int], None]] = None, mesh=None,
        runner: Optional[Runner] = None) -> Dict[str, Any]:
    """Train `config.seeds` seeds (sharded over `mesh`, default every device) in chunks.

    Writes `<run_dir>/{config.json, metrics.jsonl, tb/, checkpoints/, summary.json}`.
    `on_chunk(state, iteration)` runs after each chunk. With `resume=True` the run continues
    from the newest checkpoint in `run_dir`. `runner`: a `Runner` of an equal config whose
    compiled chunks are reused (e.g. a run and its resumption in one process). Raises
    `NonFiniteLoss` on a bad update.
    """
    from tqdm import tqdm

    mesh = mesh or default_mesh(config.seeds)
    if jax.process_count() > 1 and config.seeds % mesh.devices.size:
        raise ConfigError(f"SEEDS={config.seeds} does not split over the {mesh.devices.size} devices of "
                          f"{jax.process_count()} processes; use a multiple of {mesh.devices.size}.")
    parallel.check_divisible(config.seeds, mesh.devices.size)
    sharding = parallel.seed_sharding(mesh)
    if runner is not None and runner.config != config:
        raise ValueError("run(runner=...) needs a runner built from the same config")
    runner = runner or Runner(config)   # builds the env: a bad option fails before the run folder exists
    primary = jax.process_index() == 0   # the one process that writes the run's files
    if jax.process_count() > 1 and runner.trainer.host_judge:
        raise ConfigError("JUDGE=llm and SPLIT_UPDATE=true label on the host, which the multi-process "
                          "run does not do; run them in one process.")
    run_dir = Path(run_dir) if run_dir is not None else _shared_run_dir(config)
    run_dir.mkdir(parents=True, exist_ok=True)
    # seed i's key is the i-th of one split, whichever process trains it
    state = runner.init(jax.device_put(np.asarray(runner.keys()), sharding))
    ckpt = Checkpointer(run_dir / CKPT_DIR, keep=config.ckpt_keep)
    metrics_path = run_dir / METRICS_FILE
    done, time_offset = 0, 0.0
    if resume:
        # the structure, shapes and dtypes to restore into (host zeros: the state may span processes)
        like = jax.tree_util.tree_map(lambda x: np.zeros(x.shape, x.dtype), state)
        restored = ckpt.restore_latest(like=like, older=older_layouts(like))
        if restored is None:
            raise ResumeError(f"{run_dir / CKPT_DIR} holds no checkpoint to resume from.")
        host_state, meta = restored
        state = _place(jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(state),
                                                    jax.tree_util.tree_leaves(host_state)), sharding)
        done = int(meta["iteration"])
        rows = _read_rows(metrics_path, done)
        if primary:
            _rewrite_rows(metrics_path, rows)
        time_offset = rows[-1]["time_s"] if rows else 0.0
    else:
        rows = []
        if primary:
            write_json_atomic(run_dir / CONFIG_FILE, run_record(config, runner.trainer.env))
            metrics_path.write_text("")
    curve = [(r["env_steps"], r[RETURN_KEY]) for r in rows if r.get(RETURN_KEY) is not None]
    steps_per_iter = config.batch_size
    tb = _TensorBoard(run_dir / TB_DIR, purge_step=done * steps_per_iter + 1 if resume else None,
                      enabled=primary)
    bar = tqdm(total=config.num_iterations * steps_per_iter, initial=done * steps_per_iter,
               unit="step", unit_scale=True, disable=not (progress and primary),
               desc=f"{config.env} {config.algo}")
    start = time.time()
    try:
        with open(metrics_path if primary else os.devnull, "a") as log:
            for state, metrics, first, n in chunks(runner, state, done):
                metrics = fetch(metrics)
                for j in range(n):
                    it = first + j + 1
                    row = _row(metrics, j, it, steps_per_iter, time_offset + time.time() - start)
                    log.write(json.dumps(row) + "\n")
                    rows.append(row)
                    tb.write(row)
                    if np.any(metrics[FINITE_KEY][:, j] < 0.5):
                        log.flush()
                        raise NonFiniteLoss(_bad_update_message(metrics, j, it, config.loss_limit, ckpt))
                    if row[RETURN_KEY] is not None:
                        curve.append((row["env_steps"], row[RETURN_KEY]))
                log.flush()
                done = first + n
                if done % config.ckpt_every == 0 or done == config.num_iterations:
                    host_state = fetch(state)   # every seed, on every process (orbax: all take part)
                    ckpt.save(done, host_state, meta={"iteration": done, "config": config.to_dict()})
                    if primary:
                        save_actor(run_dir, host_state.params.actor, done)   # for imap_jax.load_policy
                bar.update(n * steps_per_iter)
                bar.set_postfix(ret=f"{curve[-1][1]:.1f}" if curve else "n/a")
                if on_chunk is not None:
                    on_chunk(state, done)
    finally:
        bar.close()
        tb.close()
        ckpt.close()
    wall = time_offset + time.time() - start
    summary = {
        "env": config.env, "algo": config.algo, "seeds": config.seeds,
        "iterations": done, "env_steps_per_seed": done * steps_per_iter,
        "final_return": curve[-1][1] if curve else None, "wall_s": round(wall, 1),
        "env_steps_per_s": round(done * steps_per_iter * config.seeds / max(wall, 1e-9), 1),
        "devices": int(mesh.devices.size), "processes": jax.process_count(),
        "labels": label_totals(rows), "curve": curve, "run_dir": str(run_dir),
    }
    if primary:
        write_json_atomic(run_dir / "summary.json", summary)
    return summary


__all__ = ["run", "Runner", "label_totals", "NonFiniteLoss", "ResumeError", "config_of", "host_judge_metrics"]
