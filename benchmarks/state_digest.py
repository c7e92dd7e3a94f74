"""Behaviour-unchanged check for refactors: toy runs of every variant and of the preference-stage
options, their final TrainState leaves and per-iteration metrics saved to one .npz, and two such
files compared array by array (bitwise).

    python benchmarks/state_digest.py OUT=before.npz      # on the commit before the change
    python benchmarks/state_digest.py OUT=after.npz       # on the change
    python benchmarks/state_digest.py COMPARE=before.npz,after.npz
    python benchmarks/state_digest.py OUT=x.npz ONLY=gru,toy_discrete/online_ipl   # some cases (a recheck)

Each case trains 2 seeds for 4 iterations (vmapped, one compiled chunk; `host` cases through
`host.Runner` with a host-side judge: collect -> labels on the host -> learn). The TrainState's
leaves are stored by their order in the flattened tree, so a regrouping of its fields that keeps
the leaves in order still compares; a case whose leaf count changed is reported as such.
"""
from __future__ import annotations

import sys

import jax
import numpy as np

TINY = ["NUM_ENVS=4", "ROLLOUT_LEN=8", "MINIBATCH_SIZE=16", "EPOCHS=2", "HIDDEN=8", "RM_HIDDEN=8",
        "RM_STEPS=2", "RM_PAIRS=4", "ENV_EPISODE_LENGTH=8", "SEEDS=2"]
ITERS = 4
ALGOS = ("imap", "imap_ga", "sparse_mappo", "dense_mappo", "sl_mappo", "online_ipl")
# (name, overrides, through the host loop)
CASES = [(f"{env}/{algo}", [f"ENV={env}", f"ALGO={algo}"], False)
         for env in ("toy_continuous", "toy_discrete") for algo in ALGOS] + [
    ("pref_buffer_recent", ["ENV=toy_continuous", "ALGO=imap", "PREF_BUFFER=16"], False),
    ("pref_buffer_fresh", ["ENV=toy_continuous", "ALGO=imap", "PREF_BUFFER=16", "PREF_NEW=fresh"], False),
    ("pref_buffer_online_ipl", ["ENV=toy_discrete", "ALGO=online_ipl", "PREF_BUFFER=16"], False),
    ("rm_warmup", ["ENV=toy_continuous", "ALGO=imap", "RM_WARMUP=6"], False),
    ("rm_warmup_buffer", ["ENV=toy_discrete", "ALGO=imap", "RM_WARMUP=6", "PREF_BUFFER=16",
                          "PREF_NEW=fresh"], False),
    ("stagger_ties", ["ENV=toy_continuous", "ALGO=imap", "STAGGER=true", "TIES=half"], False),
    ("pref_gamma1", ["ENV=toy_continuous", "ALGO=imap", "PREF_GAMMA=1"], False),
    ("host_split", ["ENV=toy_continuous", "ALGO=imap", "SPLIT_UPDATE=true"], True),
    ("host_split_buffer", ["ENV=toy_discrete", "ALGO=imap", "SPLIT_UPDATE=true", "PREF_BUFFER=16",
                           "PREF_NEW=fresh", "RM_WARMUP=4"], True),
    ("gru", ["ENV=toy_discrete", "ALGO=imap", "ACTOR=gru", "GRU_HIDDEN=8"], False),
]


def run_case(overrides, host: bool):
    """`-> (state leaves [list of arrays], metrics {name: [seeds, ITERS]})`."""
    from imap_jax import Runner, parse_overrides

    config = parse_overrides(TINY + overrides + [f"TOTAL_STEPS={ITERS * 4 * 8}"])
    runner = Runner(config)
    state = runner.init(runner.keys())
    state, metrics = runner.run_iterations(state, ITERS)
    leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(jax.device_get(state))]
    return leaves, {k: np.asarray(v) for k, v in jax.device_get(metrics).items()}


def digest(path: str, cases=CASES) -> None:
    arrays = {}
    for i, (name, overrides, host) in enumerate(cases):
        leaves, metrics = run_case(overrides, host)
        arrays[f"{name}|leaves"] = np.array(len(leaves))
        arrays.update({f"{name}|leaf{j:03d}": x for j, x in enumerate(leaves)})
        arrays.update({f"{name}|metric|{k}": v for k, v in metrics.items()})
        print(f"[{i + 1}/{len(cases)}] {name}: {len(leaves)} leaves, {len(metrics)} metrics", flush=True)
    np.savez(path, **arrays)
    print(f"wrote {path}")


def compare(path_a: str, path_b: str) -> int:
    """Every case both files hold (a file of `ONLY=` cases holds some), array by array."""
    a, b = np.load(path_a), np.load(path_b)
    cases = [c for c in CASES if f"{c[0]}|leaves" in a.files and f"{c[0]}|leaves" in b.files]
    bad = 0
    for name, _, _ in cases:
        na, nb = int(a[f"{name}|leaves"]), int(b[f"{name}|leaves"])
        if na != nb:
            print(f"{name}: {na} leaves vs {nb}")
            bad += 1
            continue
        keys = sorted({k for k in list(a.files) + list(b.files) if k.startswith(name + "|")})
        diffs = [k for k in keys if k not in a.files or k not in b.files
                 or a[k].shape != b[k].shape
                 or not np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f")]
        print(f"{name}: {'equal' if not diffs else 'DIFFERS: ' + ', '.join(diffs[:6])} ({len(keys)} arrays)")
        bad += bool(diffs)
    print(f"{len(cases) - bad} of {len(cases)} cases bitwise equal")
    return 1 if bad else 0


def main(argv) -> int:
    opts = dict(a.split("=", 1) for a in argv)
    if "COMPARE" in opts:
        return compare(*opts["COMPARE"].split(","))
    only = [n for n in opts.get("ONLY", "").split(",") if n]
    unknown = sorted(set(only) - {c[0] for c in CASES})
    if unknown:
        print(f"ONLY: unknown cases {', '.join(unknown)}; the cases are {', '.join(c[0] for c in CASES)}")
        return 2
    digest(opts.get("OUT", "state_digest.npz"), [c for c in CASES if not only or c[0] in only])
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
