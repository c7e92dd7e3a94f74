"""Env steps/s of the combat grid beside JaxMARL's SMAX, measured in the same run.

    make bench-combat                       # 512 envs, 5v5 and 10v10, ours and SMAX
    python benchmarks/bench_combat.py ENVS=512 STEPS=100 REPEATS=3 SMAX=1
    python benchmarks/bench_combat.py SMAX=0 EXTRA=1 REF=1   # also the reference engine path

Method (as REFERENCE.md section 4): B envs under `vmap`, T steps in one `lax.scan` of random
valid actions (uniform over each agent's available actions), the built-in enemy AI acting;
first call compiles, the best of REPEATS later calls is timed; env steps/s = B * T / seconds.
SMAX (`HeuristicEnemySMAX`, `smacv2_{5,10}_units`) runs in the benchmark venv `.venv-bench`
(`requirements/bench.txt`) through `benchmarks/smax_speed.py`. REF=1 also times each scenario
with the engine's sequential reference shot resolution (`sequential_shots=True`, same results),
the two compiled runs timed alternately so that both see the same load.
"""
from __future__ import annotations

import os
import platform
import re
import subprocess
import sys
import time

import jax

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import envs  # noqa: E402
from envs.core import batch_rollout  # noqa: E402
from timing import random_valid_actions, time_compiled  # noqa: E402

PAIRS = (("protoss_5_vs_5", "smacv2_5_units"), ("protoss_10_vs_10", "smacv2_10_units"))
EXTRA = ("terran_5_vs_5", "zerg_5_vs_5", "terran_10_vs_10", "zerg_10_vs_10", "protoss_10_vs_11")
SMAX_PYTHON = os.path.join(ROOT, ".venv-bench", "bin", "python")


def make_run(env, num_envs: int, steps: int):
    """jit-compiled `run(key) -> checksum` stepping `num_envs` envs for `steps` steps (random
    valid actions by the sampler the SMAX side uses too)."""
    rollout = batch_rollout(env, num_envs, steps, act=lambda s, k: random_valid_actions(k, s.avail_actions),
                            record=lambda s: s.reward.sum())
    return jax.jit(lambda key: rollout(key)[1].sum())


def bench_ours(name: str, num_envs: int, steps: int, repeats: int):
    """(compile seconds, env steps/s) of scenario `name`."""
    run = make_run(envs.make(name), num_envs, steps)
    compile_s, best = time_compiled(run, repeats)
    return compile_s, num_envs * steps / best


def bench_vs_reference(name: str, num_envs: int, steps: int, repeats: int):
    """(compile s, env steps/s, reference env steps/s): the default engine and the sequential
    reference (`sequential_shots=True`), timed alternately, best of `repeats` each."""
    runs = [make_run(envs.make(name, sequential_shots=ref), num_envs, steps)
            for ref in (False, True)]
    compile_s, _ = time_compiled(runs[0], 0)
    jax.block_until_ready(runs[1](jax.random.PRNGKey(0)))
    best = [float("inf")] * 2
    for i in range(repeats):
        for j, run in enumerate(runs):
            start = time.perf_counter()
            jax.block_until_ready(run(jax.random.PRNGKey(i + 1)))
            best[j] = min(best[j], time.perf_counter() - start)
    return compile_s, num_envs * steps / best[0], num_envs * steps / best[1]


def bench_smax(name: str, num_envs: int, steps: int, repeats: int):
    """Env steps/s of SMAX scenario `name` in the benchmark venv, or None if it is missing."""
    if not os.path.exists(SMAX_PYTHON):
        return None
    out = subprocess.run(
        [SMAX_PYTHON, os.path.join(ROOT, "benchmarks", "smax_speed.py"), name,
         str(num_envs), str(steps), str(repeats)],
        capture_output=True, text=True, check=True,
    ).stdout
    return float(re.search(r"env-steps/s=([0-9.]+)", out).group(1))


def parse_args(argv):
    opts = {"ENVS": 512, "STEPS": 100, "REPEATS": 3, "SMAX": 1, "EXTRA": 0, "REF": 0}
    for arg in argv:
        key, _, value = arg.partition("=")
        if key not in opts:
            raise SystemExit(f"unknown option {key!r}; valid: {', '.join(opts)}")
        opts[key] = int(value)
    return opts


def main(argv):
    opts = parse_args(argv)
    b, t, r = opts["ENVS"], opts["STEPS"], opts["REPEATS"]
    print(f"machine: {platform.machine()} {os.cpu_count()} cores, {platform.system()}, "
          f"jax {jax.__version__} ({jax.default_backend()}); {b} envs x {t} steps, best of {r}")
    print(f"{'scenario':<20}{'compile s':>10}{'env steps/s':>14}{'SMAX peer':>18}"
          f"{'SMAX steps/s':>14}{'ratio':>8}" + (f"{'ref steps/s':>14}{'x ref':>7}"
                                                   if opts["REF"] else ""))
    rows = [(ours, peer) for ours, peer in PAIRS]
    if opts["EXTRA"]:
        rows += [(name, None) for name in EXTRA]
    for ours, peer in rows:
        if opts["REF"]:
            compile_s, speed, ref = bench_vs_reference(ours, b, t, r)
            ref_txt = f"{ref:>14,.0f}{speed / ref:>6.2f}x"
        else:
            compile_s, speed = bench_ours(ours, b, t, r)
            ref_txt = ""
        smax = bench_smax(peer, b, t, r) if (peer and opts["SMAX"]) else None
        ratio = f"{speed / smax:.2f}x" if smax else "-"
        smax_txt = f"{smax:,.0f}" if smax else "-"
        print(f"{ours:<20}{compile_s:>10.1f}{speed:>14,.0f}{peer or '-':>18}{smax_txt:>14}"
              f"{ratio:>8}{ref_txt}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
