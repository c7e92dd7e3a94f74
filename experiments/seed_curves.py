"""Training metrics of several runs side by side, one line per seed: which seeds collapse, and when.

    python -m experiments.seed_curves <run dir> [<run dir> ...] OUT=<png> [KEYS=a,b] [EVERY=10] [LOG=a,b]

Each run dir is a trainer run (`metrics.jsonl`, `config.json`). A key is drawn per seed from
`<key>_per_seed` where the run logged it (`imap_jax.host.PER_SEED_KEYS`), else as the seed mean
(dashed). Points are averaged over EVERY iterations. Runs of one method share a colour; the run
dirs of one method's seed groups (`SEED_GROUP=`) are kept apart in the numbers as `<label>
SEED=<s>` (the same group from two OUTs: the second also names its run dir). A running run can
be drawn: its torn last line is dropped (`imap_jax.read_jsonl`). Beside the figure, `<png>.json`
holds the plotted values, so a number quoted from the figure can be read back. The keys named in
LOG= get a log y axis.
"""
from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Dict, List, Sequence

import numpy as np

DEFAULT_KEYS = ("train/episode_return", "ppo/entropy", "rm/valid_pairs")


def load_rows(run_dir: Path) -> List[Dict]:
    """A run's metrics.jsonl rows (one per iteration; a running run's torn last line dropped)."""
    from imap_jax import METRICS_FILE, read_jsonl

    return read_jsonl(run_dir / METRICS_FILE)


def series(rows: Sequence[Dict], key: str, every: int):
    """`-> (steps [P], values [P, S], per_seed)`: `key` averaged over blocks of `every` rows; `[P, 1]`
    (the seed mean) where the run has no per-seed column for it. `None` where it was never logged."""
    per_seed = all(key + "_per_seed" in r for r in rows)
    if not per_seed and not any(r.get(key) is not None for r in rows):
        return None
    vals = np.array([[np.nan if v is None else v for v in r[key + "_per_seed"]] if per_seed
                     else [np.nan if r.get(key) is None else r[key]] for r in rows], dtype=float)
    steps = np.array([r["env_steps"] for r in rows], dtype=float)
    blocks = len(rows) // every
    if blocks == 0:
        return steps, vals, per_seed
    cut = blocks * every
    with np.errstate(all="ignore"):
        return (steps[:cut].reshape(blocks, every)[:, -1],
                np.nanmean(vals[:cut].reshape(blocks, every, -1), axis=1), per_seed)


# method options shown in a run's label where its config.json differs from Config's default
LABEL_KEYS = ("judge", "rm_warmup", "pref_gamma", "ties", "awbc_beta", "awbc_norm", "stagger", "adv_norm",
              "local_delta", "pref_buffer", "pref_labels", "ent_coef")


def label_of(cfg: Dict) -> str:
    """`"<env> <algo>"` and every LABEL_KEYS option a run's config.json set away from its default."""
    from imap_jax import Config

    defaults = {f.name: f.default for f in dataclasses.fields(Config)}
    extra = "".join(f" {k.upper()}={cfg[k]}" for k in LABEL_KEYS if k in cfg and cfg[k] != defaults[k])
    return f"{cfg['env']} {cfg['algo']}{extra}"


def plot(run_dirs: Sequence[Path], out: Path, keys: Sequence[str] = DEFAULT_KEYS, every: int = 10,
         log: Sequence[str] = ()) -> Path:
    from imap_jax import CONFIG_FILE

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(keys), figsize=(5 * len(keys), 3.6), squeeze=False)
    data: Dict[str, Dict[str, Dict]] = {}
    cfgs = [json.loads((d / CONFIG_FILE).read_text()) for d in run_dirs]
    labels = [label_of(cfg) for cfg in cfgs]
    colours = {lab: i for i, lab in enumerate(dict.fromkeys(labels))}   # one colour per method
    in_legend = set()
    for run_dir, cfg, method in zip(run_dirs, cfgs, labels):
        rows, i = load_rows(run_dir), colours[method]
        label = method
        if labels.count(method) > 1:       # seed groups of one method (SEED_GROUP=): one key per group
            label = f"{method} SEED={cfg.get('seed', 0)}"
        if label in data:                  # the same seed group twice (two OUTs): keep both
            label = f"{label} ({run_dir})"
        data[label] = {}
        for ax, key in zip(axes[0], keys):
            got = series(rows, key, every)
            if got is None:
                continue
            steps, vals, per_seed = got
            data[label][key] = {"env_steps": steps.tolist(), "per_seed": per_seed,
                                "values": np.round(vals, 4).T.tolist()}
            for s in range(vals.shape[1]):
                ax.plot(steps, vals[:, s], color=f"C{i}", ls="-" if per_seed else "--", lw=1.2,
                        label=None if (key, method) in in_legend else method)
                in_legend.add((key, method))          # one legend entry per method and panel
    for ax, key in zip(axes[0], keys):
        ax.set_title(key + (" (log)" if key in log else ""))
        if key in log:
            ax.set_yscale("log")
        ax.set_xlabel("env steps per seed")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    out.with_name(out.name + ".json").write_text(json.dumps(data, indent=1))
    return out


def main(argv: Sequence[str]) -> int:
    from imap_jax import split_keys

    dirs = [a for a in argv if "=" not in a]
    own, _ = split_keys([a for a in argv if "=" in a], ("out", "keys", "every", "log"))
    if not dirs or "out" not in own:
        print(__doc__.strip().splitlines()[2].strip())
        return 2
    missing = [d for d in dirs if not (Path(d) / "metrics.jsonl").exists()]
    if missing:
        print(f"no metrics.jsonl in {', '.join(missing)}")
        return 2
    keys = own["keys"].split(",") if "keys" in own else DEFAULT_KEYS
    log = own["log"].split(",") if "log" in own else ()
    unknown = set(log) - set(keys)
    if unknown:
        print(f"LOG= names {', '.join(sorted(unknown))}, not among the plotted KEYS={','.join(keys)}")
        return 2
    print(plot([Path(d) for d in dirs], Path(own["out"]), keys, int(own.get("every", 10)), log))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
