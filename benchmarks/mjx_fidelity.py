"""The fidelity test's errors against mamujoco_v1, printed: the numbers of docs/envs.md.

Runs the protocol of `tests/envs/test_mamujoco_fidelity.py` (its own functions) on the reference's
150-step random trajectory (seed 0) and prints one markdown row per task and backend:
- `BACKEND=mjx`: from each reference state (qpos, qvel, solver warm start) one env step of
  `physics="faithful"` under the same actions: absolute error median, p99 and max over every
  agent's observation entries, the worst agent's p99, the reward's max, terminations;
- `BACKEND=native`: the native env run free from the reference's first state: steps whose
  carried float64 state equals the reference's bit for bit (of those that continue an episode),
  observation, global state and reward max errors, terminations.
Needs the test extra (gymnasium, gymnasium-robotics).

    python benchmarks/mjx_fidelity.py TASKS=humanoid_9_8,humanoidstandup_9_8 BACKEND=mjx,native
"""
from __future__ import annotations

import os
import sys

import numpy as np

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path[:0] = [ROOT, os.path.join(ROOT, "tests"), os.path.join(ROOT, "tests", "envs")]

from test_mamujoco_fidelity import mjx_one_step, native_free_run  # noqa: E402


def _terminations(ours, ref) -> str:
    falls = int(np.sum(ref))
    return (("identical" if np.array_equal(ours, ref) else "**differ**")
            + (f" ({falls} falls in {len(ref)} steps)" if falls else ""))


def mjx_row(name: str) -> str:
    env, rec, out = mjx_one_step(name)
    per_agent = [np.abs(out.final_obs[:, i, : env.obs_sizes[i]] - np.array([o[i] for o in rec["obs"]]))
                 for i in range(env.num_agents)]
    obs = np.concatenate([e.ravel() for e in per_agent])
    p99 = [np.quantile(e, 0.99) for e in per_agent]
    worst = int(np.argmax(p99))
    reward = np.abs(out.metrics["episode_return"] - np.array(rec["reward"]))
    return (f"| {name} | {np.median(obs):.1e} | {np.quantile(obs, 0.99):.1e} | {obs.max():.1e} | "
            f"{p99[worst]:.1e} (agent {worst}) | {reward.max():.1e} | "
            f"{_terminations(out.terminated, np.array(rec['term']))} |")


def native_row(name: str) -> str:
    env, rec, ref_rows, restart, (obs, gstate, reward, term, rows) = native_free_run(name)
    cont = ~restart[1:]
    exact = np.all(rows[:-1][cont][:, 2:] == ref_rows[1:][cont][:, 2:], axis=1)
    refs = [np.array([o[i] for o in rec["obs"]]) for i in range(env.num_agents)]
    errs = [np.abs(obs[:, i, : env.obs_sizes[i]] - ref) for i, ref in enumerate(refs)]
    obs_err = max(e.max() for e in errs)
    # relative to the value's size where it is above 1 (float32 keeps ~6e-8 of it)
    obs_rel = max((e / np.maximum(np.abs(ref), 1.0)).max() for e, ref in zip(errs, refs))
    state_err = np.abs(gstate - rec["state"]).max()
    reward_err = np.abs(reward - rec["reward"]).max()
    return (f"| {name} | {int(exact.sum())} of {int(cont.sum())} | {obs_err:.1e} ({obs_rel:.1e}) | {state_err:.1e} | "
            f"{reward_err:.1e} | {_terminations(term, rec['term'])} |")


HEADERS = {
    "mjx": ("MJX `faithful`, one step from each reference state (abs error)",
            "| task | obs median | obs p99 | obs max | worst agent's p99 | reward max | termination |"),
    "native": ("native, run free from the reference's first state (abs error)",
               "| task | steps with the state bit for bit (of those continuing an episode) | obs max "
               "(relative to max(1, abs value)) "
               "| global state max | reward max | termination |"),
}
ROWS = {"mjx": mjx_row, "native": native_row}


def main(argv):
    opts = dict(a.split("=", 1) for a in argv)
    tasks = opts.get("TASKS", "humanoid_9_8").split(",")
    backends = opts.get("BACKEND", "mjx,native").split(",")
    for backend in backends:
        title, header = HEADERS[backend]
        print(f"\n{title}\n\n{header}\n" + "|---" * (header.count("|") - 1) + "|", flush=True)
        for name in tasks:
            print(ROWS[backend](name), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
