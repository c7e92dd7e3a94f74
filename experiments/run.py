"""One command per paper result: `python -m experiments.run NAME BUDGET=reduced|full [KEY=value ...]`.

    make exp-mamujoco BUDGET=reduced ENVS=halfcheetah_2x3     # MaMuJoCo table (4 tasks x variants)
    make exp-combat   BUDGET=reduced                          # combat table (9 scenarios x variants)
    make exp-ablation BUDGET=reduced                          # ablation 1: imap (LA) vs imap_ga (GA)
    make exp-judges   BUDGET=reduced                          # JUDGE=rule vs features vs llm, 5v5

Experiments (`EXPERIMENTS`): each is a list of tasks and a list of entries (a label and the Config
overrides that make it, e.g. `imap_llm` = `ALGO=imap JUDGE=llm`). For every task and entry the
seeds train vmapped in one compiled call through the trusted host loop (`imap_jax.host.run`:
checkpoints, NaN stop, metrics.jsonl, TensorBoard), each in its own run directory under
`<OUT>/<name>_<budget>/runs/`. After every chunk of iterations the current policy of every
seed is scored by the deterministic policy (`imap_jax.evaluate`) on `EVAL_EPISODES` episodes:
that is the learning curve, and its last point is the final score (MaMuJoCo: total episode
reward; combat: win rate in %). The curve and each seed's best policy so far are kept in the run
directory (`EvalLog`: eval.jsonl, eval_best.npz), so a resumed entry continues the same curve.
After training, each seed's best policy (by those scores) plays 10x `EVAL_EPISODES` episodes:
marl-eval's absolute metric. After each (task, entry)
`results.json` is rewritten and `experiments/report.py` makes `table.md` (mean +- std, rliable
IQM with 95% CI, the paper's numbers beside), `curves.png`, `boxes.png` and `marl_eval.json`
(the layout of instadeepai/marl-eval, to compare with Mava and BenchMARL using its tools; one
file per set its pipeline takes as it is, `marl_eval.md` says what each holds).
Entries already in results.json are skipped, so a killed experiment continues where it stopped (`RESTART=true` starts over).
Each row records `code`, the git commit that trained it (`+dirty` with uncommitted edits). Entries
run in separate processes, each with its own OUT, go into one table with `python -m experiments.merge`.

Budgets: `full` is the paper's (10M env steps, 5 seeds, Appendix C hyperparameters); `cpu` is the
paper's setting at a CPU's budget (Appendix C sizes, epochs and episode lengths, 1M env steps,
3 seeds: ~10 min per MaMuJoCo entry on 2 cores with native physics); `reduced` finishes in
minutes per entry on a laptop CPU (2 seeds, small batches: a smoke-scale result, not the
paper's). Options: `ENVS=a,b` and `ALGOS=label,label` subsets; `SEEDS`, `EVAL_EPISODES`,
`OUT`; any other `KEY=value` is a Config override applied on top of the budget.
Cells (docs/runs.md, "An experiment's cells on a cluster"): `LIST=true` prints each (task,
entry) cell with its index, state and the command that runs it alone; `CELL=<index>[,...]` runs
those; `SEED_GROUP=k` makes each group of k seeds of an entry a cell of its own; `CLUSTER=ray`
sends each cell to the Ray cluster at `RAY_ADDRESS` as one task (`experiments/cluster.py`;
`CELL_CPUS`, `CELL_GPUS`, `RETRIES`; the `cluster` extra).
`JUDGE=llm` entries need `LLM_URL` (an OpenAI-compatible server, docs/judges.md), given as a key
(`LLM_URL=http://...`) or in the environment, and are skipped with a message when neither is set.
"""
from __future__ import annotations

import fcntl
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Sequence, Tuple

import jax
import numpy as np

from experiments import paper, report

MAMUJOCO_TASKS = ("halfcheetah_2x3", "hopper_3x1", "swimmer_2x1", "reacher_2x1")
COMBAT_SCENARIOS = tuple(f"{race}_{size}" for race in ("protoss", "terran", "zerg")
                         for size in ("5_vs_5", "10_vs_10", "10_vs_11"))
FIVE_VS_FIVE = tuple(s for s in COMBAT_SCENARIOS if s.endswith("_5_vs_5"))
TOY_TASKS = ("toy_continuous", "toy_discrete")
LLM_URL_VAR = "LLM_URL"

Entry = Tuple[str, Tuple[str, ...]]   # (label, Config overrides)
SPARSE_MAPPO = ("sparse_mappo", ("ALGO=sparse_mappo",))
ONLINE_IPL = ("online_ipl", ("ALGO=online_ipl",))
BASELINES: Tuple[Entry, ...] = (SPARSE_MAPPO, ONLINE_IPL, ("sl_mappo", ("ALGO=sl_mappo",)))
IMAP = ("imap", ("ALGO=imap", "JUDGE=rule"))
IMAP_LLM = ("imap_llm", ("ALGO=imap", "JUDGE=llm"))
IMAP_FEATURES = ("imap_features", ("ALGO=imap", "JUDGE=features"))
IMAP_GA = ("imap_ga", ("ALGO=imap_ga", "JUDGE=rule"))
# not in the paper: PPO on the sparse reward until the first labelled pair (docs/trainer.md)
IMAP_WARMUP = ("imap_warmup", ("ALGO=imap", "JUDGE=rule", "RM_WARMUP=100"))


@dataclass(frozen=True)
class Experiment:
    name: str
    tasks: Tuple[str, ...]
    entries: Tuple[Entry, ...]
    description: str

    @property
    def label(self) -> str:
        """The results file's `experiment` field: `"<name> (<description>)"` (`experiment_named` reads it)."""
        return f"{self.name} ({self.description})"


EXPERIMENTS: Dict[str, Experiment] = {e.name: e for e in (
    Experiment("mamujoco", MAMUJOCO_TASKS, BASELINES + (IMAP, IMAP_GA),
               "Table 'Performance on MAMuJoCo tasks' (total episode reward)"),
    Experiment("combat", COMBAT_SCENARIOS, BASELINES + (IMAP, IMAP_FEATURES, IMAP_LLM, IMAP_WARMUP),
               "Table 'Performance comparison on SMACv2 scenarios' (win rate %)"),
    Experiment("ablation", MAMUJOCO_TASKS + COMBAT_SCENARIOS, (IMAP_GA, IMAP),
               "Ablation 1: IMAP-GA (one global advantage) vs IMAP-LA (dual streams)"),
    # the pipeline end to end in seconds (every budget is the toy one): a check of a cluster set-up
    Experiment("toy", TOY_TASKS, (SPARSE_MAPPO, ("sl_mappo", ("ALGO=sl_mappo",)), IMAP),
               "The toy tasks: a seconds-long check of the pipeline (not a paper result)"),
    Experiment("judges", FIVE_VS_FIVE,
               (("imap_rule", ("ALGO=imap", "JUDGE=rule")), IMAP_FEATURES, IMAP_LLM),
               "Preference judges on the 5v5 scenarios: rule vs features vs llm (win rate %)"),
    # issue 26's decisive questions, one command each (experiments/results/<name>_cpu/README.md)
    Experiment("pref_gamma", MAMUJOCO_TASKS,
               (IMAP, ("imap_pref_gamma1", IMAP[1] + ("PREF_GAMMA=1",))),
               "Q1: the BT logit's discount, gamma^t (the paper) vs a plain sum (PREF_GAMMA=1)"),
    Experiment("ties", ("protoss_5_vs_5", "terran_5_vs_5", "terran_10_vs_10"),
               (IMAP, ("imap_ties_half", IMAP[1] + ("TIES=half",)), ONLINE_IPL,
                ("online_ipl_ties_half", ONLINE_IPL[1] + ("TIES=half",))),
               "Q2: rule-judge ties dropped (TIES=drop) vs labelled 1/2 (TIES=half, the paper's >=)"),
    Experiment("awbc_beta", ("hopper_3x1", "halfcheetah_2x3"),
               (ONLINE_IPL, ("online_ipl_beta0.2", ONLINE_IPL[1] + ("AWBC_BETA=0.2",)),
                ("online_ipl_beta0.02", ONLINE_IPL[1] + ("AWBC_BETA=0.02",)),
                ("online_ipl_norm", ONLINE_IPL[1] + ("AWBC_NORM=true", "AWBC_BETA=1"))),
               "Q3: Online-IPL's AWBC temperature: BETA (the paper), 0.2, 0.02, batch-normalised"),
    Experiment("local_adv", ("halfcheetah_2x3",),
               (IMAP, ("imap_delta_paper", IMAP[1] + ("LOCAL_DELTA=paper",)),
                ("imap_per_agent", IMAP[1] + ("ADV_NORM=per_agent",)), IMAP_GA),
               "Q4: IMAP's local streams (exact / paper delta, per-agent normalisation) vs IMAP-GA"),
    # issue 30's learnability check of the robots added for JaxMARL users (not in the paper)
    Experiment("robots", ("walker2d_2x3", "ant_4x2", "humanoid_9_8", "humanoidstandup_9_8"),
               (("dense_mappo", ("ALGO=dense_mappo",)), IMAP, SPARSE_MAPPO),
               "The robots added for JaxMARL users: dense MAPPO above a random policy, IMAP vs "
               "SparseMAPPO on sparse rewards (not a paper table)"),
    Experiment("sparse_fall", ("halfcheetah_2x3",),
               (SPARSE_MAPPO, ("sparse_mappo_stagger", SPARSE_MAPPO[1] + ("STAGGER=true",)),
                ("sparse_mappo_adv_norm_none", SPARSE_MAPPO[1] + ("ADV_NORM=none",)),
                ("sparse_mappo_ent0", SPARSE_MAPPO[1] + ("ENT_COEF=0",))),
               "Q5: why SparseMAPPO ends below its initial policy on halfcheetah"),
)}

# Budgets per env family. full = the paper (Appendix C defaults from Config, 10M steps, 5 seeds;
# the SMACv2 agents are GRU(128) + 2 FC, hence ACTOR=gru for the combat grid).
FULL = {"continuous": (), "combat": ("ACTOR=gru",)}
FULL_SEEDS, FULL_EVAL_EPISODES, FULL_STEPS = 5, 32, 10_000_000
REDUCED = {
    # 8 envs x 256 steps: each env finishes a 1000-step episode every ~4 iterations
    "continuous": ("TOTAL_STEPS=40960", "NUM_ENVS=8", "ROLLOUT_LEN=256", "EPOCHS=5", "CHUNK_ITERS=5",
                   "CKPT_EVERY=20"),
    # 16 envs x 64 steps of <= 200-step battles (AI battles end in 20-60 steps)
    "combat": ("TOTAL_STEPS=20480", "NUM_ENVS=16", "ROLLOUT_LEN=64", "EPOCHS=5", "CHUNK_ITERS=5",
               "CKPT_EVERY=20"),
}
REDUCED_SEEDS, REDUCED_EVAL_EPISODES = 2, 8
# the toy tasks, whatever the budget: 4 iterations of 64 env steps, a checkpoint every 2
TOY = ("TOTAL_STEPS=256", "NUM_ENVS=4", "ROLLOUT_LEN=16", "MINIBATCH_SIZE=32", "EPOCHS=1", "HIDDEN=16",
       "ENV_EPISODE_LENGTH=8", "CHUNK_ITERS=1", "CKPT_EVERY=2", "CKPT_KEEP=3")
# cpu = the paper's setting (Appendix C defaults from Config) at 1M env steps
CPU = {"continuous": ("TOTAL_STEPS=1000000",), "combat": ("TOTAL_STEPS=1000000", "ACTOR=gru")}
CPU_SEEDS, CPU_EVAL_EPISODES = 3, 8
BUDGETS = ("reduced", "cpu", "full")
ABSOLUTE_FACTOR = 10   # marl-eval's absolute metric: the best policy on 10x the evaluation episodes
EXPERIMENT_KEYS = ("budget", "envs", "algos", "seeds", "eval_episodes", "out", "restart", "list", "cell",
                   "cluster", "cell_cpus", "cell_gpus", "retries", "seed_group")
SEED_GROUP_KEY = "seed_group"   # in a row trained by a seed-group cell: the group's size
CELL_FILE = "cell.json"   # in a run directory: the finished cell's results rows (and its budget)
CELL_LOCK = "cell.lock"   # held while a process trains the cell


def experiment_named(label: str) -> Optional[Experiment]:
    """The Experiment whose `label` a results file's `experiment` field holds (its first word is
    the name), or None for a name this module does not define."""
    words = str(label).split()
    return EXPERIMENTS.get(words[0]) if words else None


def family_of(task: str) -> str:
    return "combat" if task in COMBAT_SCENARIOS else "toy" if task in TOY_TASKS else "continuous"


def machine() -> str:
    """The accelerator and core count, without host names."""
    devices = jax.local_devices()
    return (f"{devices[0].platform.upper()} ({devices[0].device_kind}) x{len(devices)}, "
            f"{os.cpu_count()} CPU cores, {platform.system()} {platform.machine()}, jax {jax.__version__}")


def parse(args: Sequence[str]) -> Tuple[Dict[str, str], List[str]]:
    """Split `KEY=value` args into experiment options and Config overrides."""
    from imap_jax import ConfigError, split_keys

    try:
        opts, overrides = split_keys(args, EXPERIMENT_KEYS)
    except ConfigError as err:
        raise SystemExit(str(err)) from None
    budget = opts.setdefault("budget", "reduced")
    if budget not in BUDGETS:
        raise SystemExit(f"BUDGET={budget} is unknown; use one of {', '.join(BUDGETS)}.")
    return opts, overrides


def _budget_overrides(budget: str, task: str, seeds: int) -> List[str]:
    if family_of(task) == "toy":
        return [f"SEEDS={seeds}", *TOY]
    if budget == "full":
        return [f"TOTAL_STEPS={FULL_STEPS}", f"SEEDS={seeds}", *FULL[family_of(task)]]
    if budget == "cpu":
        return [f"SEEDS={seeds}", *CPU[family_of(task)]]
    return [f"SEEDS={seeds}", *REDUCED[family_of(task)]]


def score_of(scores: Dict[str, np.ndarray], family: str) -> np.ndarray:
    """`[S]` per-seed score: mean return (MaMuJoCo) or win rate in % (combat)."""
    from imap_jax import WON_KEY

    if family == "combat" and WON_KEY in scores:
        return 100.0 * np.mean(scores[WON_KEY], axis=1)
    return np.mean(scores["return"], axis=1)


EVAL_FILE = "eval.jsonl"      # in a run directory: one line per evaluation of the learning curve
BEST_FILE = "eval_best.npz"   # each seed's best actor so far (marl-eval's absolute metric), its score


class EvalLog:
    """The learning curve of one run directory, kept on disk so that a resumed run continues the
    same curve: `eval.jsonl` holds one line per evaluation (iteration, env steps, per-seed score,
    every episode's return and win), `eval_best.npz` each seed's best actor so far with its score
    and iteration. The best file is written before the line, so every line on disk is accounted
    for in it. `resume(upto)` keeps the lines up to the checkpoint a resume starts from (the later
    ones are evaluated again as the run repeats those iterations, bitwise equal to an unbroken run).
    """

    def __init__(self, run_dir: Path):
        self.path, self.best_path = Path(run_dir) / EVAL_FILE, Path(run_dir) / BEST_FILE
        self.points: List[Dict[str, object]] = []
        self.best: Dict[str, object] = {}

    def clear(self) -> None:
        """A fresh run: no curve yet."""
        self.points, self.best = [], {}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.path.write_text("")
        self.best_path.unlink(missing_ok=True)

    def resume(self, upto: int, actor_like) -> None:
        """Read the curve back: the lines with iteration <= `upto` (a torn last line is dropped;
        the file is rewritten with them) and the best actors (`actor_like()`: the actor pytree,
        seed axis first, whose structure the best file's arrays fill)."""
        from imap_jax import read_jsonl

        self.points, self.best = [], {}
        if self.path.exists():
            self.points = [point for point in read_jsonl(self.path) if point["iteration"] <= upto]
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_text("".join(json.dumps(p) + "\n" for p in self.points))
        tmp.replace(self.path)
        if self.best_path.exists():
            with np.load(self.best_path) as saved:
                leaves = [saved[f"leaf_{i}"] for i in range(int(saved["num_leaves"]))]
                treedef = jax.tree_util.tree_structure(actor_like())
                self.best = {"actor": jax.tree_util.tree_unflatten(treedef, leaves),
                             "score": saved["score"], "iteration": saved["iteration"]}

    def has(self, iteration: int) -> bool:
        return any(p["iteration"] == iteration for p in self.points)

    def add(self, iteration: int, env_steps: int, scores: Dict[str, np.ndarray], score: np.ndarray,
            actor) -> None:
        """One evaluation: `scores` {"return": [S, E], "won": [S, E]}, `score` [S], `actor` the
        seeds' actor parameters (host arrays)."""
        if keep_best(self.best, actor, score, iteration):
            leaves = jax.tree_util.tree_leaves(self.best["actor"])
            tmp = self.best_path.with_name(self.best_path.name + ".tmp")
            with open(tmp, "wb") as f:
                np.savez(f, num_leaves=len(leaves), score=self.best["score"],
                         iteration=self.best["iteration"], **{f"leaf_{i}": x for i, x in enumerate(leaves)})
            tmp.replace(self.best_path)
        point = {"iteration": int(iteration), "env_steps": int(env_steps),
                 "score": [float(x) for x in score],
                 **{k: np.asarray(v, np.float64).tolist() for k, v in scores.items()}}
        with open(self.path, "a") as f:
            f.write(json.dumps(point) + "\n")
        self.points.append(point)

    @property
    def steps(self) -> List[int]:
        return [int(p["env_steps"]) for p in self.points]

    def curves(self) -> np.ndarray:
        """`[S, K]` per-seed score at every evaluation."""
        return np.array([p["score"] for p in self.points], np.float64).reshape(len(self.points), -1).T

    def episodes(self) -> List[Dict[str, np.ndarray]]:
        """Per evaluation `{"return": [S, E], "won": [S, E] (combat)}`."""
        return [{k: np.asarray(v) for k, v in p.items() if k not in ("iteration", "env_steps", "score")}
                for p in self.points]


def train_entry(task: str, label: str, overrides: Sequence[str], run_dir: Path,
                eval_episodes: int) -> List[Dict[str, object]]:
    """Train every seed of one (task, entry); `-> one results row per seed`. A run directory with
    checkpoints is resumed, its learning curve and best policies read back from `EvalLog`."""
    import imap_jax
    from imap_jax import (
        CKPT_DIR, METRICS_FILE, RETURN_KEY, Checkpointer, Trainer, config_of, load_checkpoint, make_evaluator,
        parse_overrides, read_jsonl,
    )

    config = parse_overrides([f"ENV={task}", *overrides])
    trainer = Trainer(config)   # only its env and policy, for the evaluator
    evaluator = jax.jit(jax.vmap(make_evaluator(trainer.env, trainer.policy, eval_episodes)))
    eval_keys = jax.random.split(jax.random.PRNGKey(config.seed + 1), config.seeds)
    log = EvalLog(run_dir)

    def on_chunk(state, iteration):
        scores = jax.device_get(evaluator(state.params.actor, eval_keys))
        log.add(iteration, iteration * config.batch_size, scores, score_of(scores, config.family),
                jax.device_get(state.params.actor))

    ckpt_dir, upto = run_dir / CKPT_DIR, None
    if ckpt_dir.exists() and any(ckpt_dir.iterdir()):
        ckpt = Checkpointer(ckpt_dir)
        upto = ckpt.latest_step()   # None: only a torn write, nothing to resume from
        ckpt.close()
    resume = upto is not None
    if resume:
        print(f"  resuming {run_dir}", flush=True)
        config = config_of(run_dir)
        log.resume(upto, lambda: jax.eval_shape(
            jax.vmap(trainer.init), jax.random.split(jax.random.PRNGKey(config.seed), config.seeds)).params.actor)
        if not log.has(upto):   # killed between the checkpoint and its evaluation, or an older run dir
            if not log.points and upto > min(config.chunk_iters, config.ckpt_every):
                print(f"  note: {run_dir} has no {EVAL_FILE} from before the resume (older code): "
                      f"its curve starts at iteration {upto}", flush=True)
            _, _, state, iteration = load_checkpoint(run_dir)
            on_chunk(state, iteration)
    else:
        log.clear()
    summary = imap_jax.run(config, run_dir, progress=True, resume=resume, on_chunk=on_chunk)
    rows = read_jsonl(run_dir / METRICS_FILE)
    train_steps = [r["env_steps"] for r in rows]
    train_curve = np.array([[np.nan if v is None else v for v in r[RETURN_KEY + "_per_seed"]]
                            for r in rows]).T
    steps, curves = log.steps, log.curves()
    absolute_evaluator = jax.jit(jax.vmap(make_evaluator(trainer.env, trainer.policy,
                                                         ABSOLUTE_FACTOR * eval_episodes)))
    absolute = jax.device_get(absolute_evaluator(log.best["actor"], jax.random.split(
        jax.random.PRNGKey(config.seed + 2), config.seeds)))
    out = []
    for s in range(config.seeds):
        out.append({
            "env": task, "algo": label, "seed": config.seed + s,
            "final": float(curves[s, -1]) if curves.shape[1] else float("nan"),
            "steps": steps, "curve": [float(x) for x in curves[s]],
            "train_steps": train_steps,
            "train_return": [None if np.isnan(x) else float(x) for x in train_curve[s]],
            "wall_s": summary["wall_s"], "env_steps_per_s": summary["env_steps_per_s"],
            "run_dir": str(run_dir),
            "absolute_step": int(log.best["iteration"][s]) * config.batch_size,
            **episode_fields(log.episodes(), absolute, s),
        })
    return out


def keep_best(best: Dict[str, object], actor, score: np.ndarray, iteration: Optional[int] = None) -> bool:
    """Keep, per seed, the actor parameters (host arrays, leading seed axis) of its best score
    (and the iteration it came from, `best["iteration"]`); `-> whether any seed's best changed`."""
    score = np.asarray(score, np.float64)
    it = np.full(score.shape, -1 if iteration is None else int(iteration), np.int64)
    if not best:
        best["actor"], best["score"], best["iteration"] = actor, score, it
        return True
    better = score > best["score"]
    best["actor"] = jax.tree_util.tree_map(
        lambda new, old: np.where(better.reshape((-1,) + (1,) * (np.ndim(new) - 1)), new, old),
        actor, best["actor"])
    best["score"] = np.where(better, score, best["score"])
    best["iteration"] = np.where(better, it, best["iteration"])
    return bool(better.any())


def episode_fields(episodes: Sequence[Dict[str, np.ndarray]], absolute: Dict[str, np.ndarray],
                   s: int) -> Dict[str, object]:
    """Seed `s`'s per-episode evaluation scores for the marl-eval file (`report.marl_eval_json`):
    `eval_returns [K][E]` (and `eval_won [K][E]` on combat) at every evaluation, and
    `absolute_returns` / `absolute_won` `[10 E]` of the seed's best policy."""
    from imap_jax import WON_KEY

    fields: Dict[str, object] = {
        "eval_returns": [[float(x) for x in e["return"][s]] for e in episodes],
        "absolute_returns": [float(x) for x in absolute["return"][s]]}
    if WON_KEY in absolute:
        fields["eval_won"] = [[float(x) for x in e[WON_KEY][s]] for e in episodes]
        fields["absolute_won"] = [float(x) for x in absolute[WON_KEY][s]]
    return fields


def paper_table(runs: Sequence[Dict[str, object]]) -> str:
    """Markdown: the paper's mean +- std for the tasks and labels present in `runs`."""
    algos = list(dict.fromkeys(str(r["algo"]) for r in runs))
    tasks = list(dict.fromkeys(str(r["env"]) for r in runs))
    lines = ["| task | " + " | ".join(algos) + " |", "|---" * (len(algos) + 1) + "|"]
    for task in tasks:
        cells = []
        for algo in algos:
            ref = paper.paper_score(task, algo)
            cells.append(f"{ref[0]:.1f} ± {ref[1]:.1f}" if ref else "-")
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def replace_entries(runs: Sequence[Dict[str, object]], new: Sequence[Dict[str, object]]) -> List[Dict[str, object]]:
    """`runs` without what `new` replaces, then `new`: a (task, entry) of `new` replaces all of
    its seeds, except rows of a seed group (`SEED_GROUP`), which replace the rows of their own
    seeds and any rows of that (task, entry) trained without groups."""
    whole = {(r["env"], r["algo"]) for r in new if SEED_GROUP_KEY not in r}
    grouped = {(r["env"], r["algo"], r["seed"]) for r in new if SEED_GROUP_KEY in r}
    grouped_entries = {key[:2] for key in grouped}

    def kept(r) -> bool:
        entry = (r["env"], r["algo"])
        if entry in whole:
            return False
        if entry in grouped_entries:
            return SEED_GROUP_KEY in r and (*entry, r["seed"]) not in grouped
        return True
    return [r for r in runs if kept(r)] + list(new)


def code_version() -> str:
    """The code's git commit (short hash), `+dirty` when tracked files differ from it;
    `unknown` outside a git checkout. Recorded in every results row (`code`)."""
    root = Path(__file__).resolve().parent.parent

    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True,
                              check=True).stdout.strip()
    try:
        head = git("rev-parse", "--short", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def utc_now() -> str:
    return time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())


def write_results(path: Path, experiment: Experiment, opts, command: str, runs) -> None:
    results = {"experiment": experiment.label,
               "budget": {"name": opts["budget"], "seeds": opts["seeds"],
                          "eval_episodes": opts["eval_episodes"], "overrides": opts["overrides"]},
               "machine": machine(), "command": command, "date": utc_now(), "runs": runs}
    write_results_file(path, results)


def write_results_file(path: Path, results: Dict[str, object]) -> None:
    """Write `results` to `path` atomically, then the report beside it (table.md with the
    paper's numbers appended, curves.png, boxes.png, the marl-eval files)."""
    runs = results["runs"]
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(results, indent=1))
    tmp.replace(path)
    paths = report.write_report(path)
    table = paths["table"]
    table.write_text(table.read_text() + "\nThe paper's numbers (10M steps, 5 seeds):\n\n" + paper_table(runs))


@contextmanager
def locked(path: Path) -> Iterator[None]:
    """An exclusive lock on the file `path` (created if missing) while the block runs; released
    when the process dies, so a killed holder never leaves it stale (`fcntl.flock`)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


@dataclass(frozen=True)
class Cell:
    """One (task, entry) of an experiment, or with `SEED_GROUP=k` one group of k of its seeds:
    what one process (or one cluster task) trains. `index` numbers the cells of the selection
    (ENVS x ALGOS [x seed groups], in order), skipped ones included, so `CELL=<index>` names the
    same cell wherever it runs."""
    index: int
    task: str
    label: str
    config: Tuple[str, ...]   # every Config override: the budget's, the entry's, the command's
    run_dir: str
    seeds: Tuple[int, ...] = ()   # a seed group's seeds (SEED=first SEEDS=k); () = every seed of the entry
    group: int = 0                # its number among the entry's groups


def finished_rows(run_dir: Path, budget: Dict[str, object]) -> Optional[List[Dict[str, object]]]:
    """The rows a finished cell left in `run_dir/cell.json`, if it was trained with `budget`
    (the fields experiments.merge requires to match); else None."""
    from experiments.merge import MATCH

    path = Path(run_dir) / CELL_FILE
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if any(saved.get("budget", {}).get(k) != budget.get(k) for k in MATCH):
        return None
    return saved["rows"]


def run_cell(cell: Cell, eval_episodes: int, code: str, budget: Dict[str, object],
             reuse: bool = True) -> List[Dict[str, object]]:
    """Train one cell (`train_entry`: a run directory with checkpoints is resumed) and leave its
    rows in `cell.json` beside the run, so a driver that dies before recording them finds them.
    Holds the cell's lock meanwhile: a second process on the same cell waits, then (`reuse`)
    takes the rows the first one left instead of training again."""
    run_dir = Path(cell.run_dir)
    with locked(run_dir / CELL_LOCK):
        rows = finished_rows(run_dir, budget) if reuse else None
        if rows is not None:
            return rows
        (run_dir / CELL_FILE).unlink(missing_ok=True)
        rows = train_entry(cell.task, cell.label, cell.config, run_dir, eval_episodes)
        trained = {"code": code, "machine": machine(), "date": utc_now()}   # on a cluster: the node's
        for row in rows:
            row.update(trained)
            if cell.seeds:
                row[SEED_GROUP_KEY] = len(cell.seeds)
        tmp = run_dir / (CELL_FILE + ".tmp")
        tmp.write_text(json.dumps({"budget": budget, "task": cell.task, "label": cell.label, "rows": rows}))
        tmp.replace(run_dir / CELL_FILE)
    return rows


class Results:
    """`<OUT>/<name>_<budget>/results.json` and its report, updated as cells finish. Each update
    re-reads the file under a lock and replaces only the cell it brings (`replace_entries`), so
    several processes (CELL=..., a cluster driver) can share one OUT."""

    def __init__(self, path: Path, experiment: Experiment, opts: Dict[str, object], command: str,
                 restart: bool):
        self.path, self.experiment, self.opts, self.command = path, experiment, opts, command
        self.fresh = restart   # RESTART=true: the first write drops what the file held
        self.runs: List[Dict[str, object]] = [] if restart else self._read()

    def _read(self) -> List[Dict[str, object]]:
        return json.loads(self.path.read_text())["runs"] if self.path.exists() else []

    def done(self, task: str, label: str, seeds: Sequence[int] = ()) -> bool:
        """Whether (task, entry) has rows (with `seeds`: a row of each of those seeds)."""
        held = {r["seed"] for r in self.runs if r["env"] == task and r["algo"] == label}
        return set(seeds) <= held if seeds else bool(held)

    def record(self, rows: Sequence[Dict[str, object]] = ()) -> None:
        """Add `rows` (one cell's) to the file. Each row keeps its own provenance: the `command`
        of the process recording it (one OUT collects the runs of many commands, and the file's
        top-level `command` is only its last writer's), and `date` and `machine` where
        `run_cell` left none (a cell.json of older code)."""
        if rows:
            own = {"command": self.command, "date": utc_now(), "machine": machine()}
            rows = [{**own, **row} for row in rows]
        with locked(self.path.with_name(self.path.name + ".lock")):
            base = [] if self.fresh else self._read()
            self.runs = replace_entries(base, rows) if rows else base
            self.fresh = False
            if self.runs:
                write_results(self.path, self.experiment, self.opts, self.command, self.runs)


def cell_command(name: str, opts: Dict[str, object], argv_rest: Sequence[str], cell: Cell) -> str:
    """The command that runs `cell` alone (same budget, options and overrides; a seed group by
    its number among its entry's groups)."""
    keep = [a for a in argv_rest if a.split("=", 1)[0].lower() not in ("envs", "algos", "list", "cell", "cluster", "restart")]
    group = [f"CELL={cell.group}"] if cell.seeds else []
    return shlex.join(["python", "-m", "experiments.run", name, *keep, f"ENVS={cell.task}", f"ALGOS={cell.label}",
                       *group])


def seed_groups(seeds: int, group: int, base: int) -> List[Tuple[int, ...]]:
    """The seeds `base .. base + seeds - 1` in groups of `group` (`[()]`: one cell, no groups)."""
    if not group:
        return [()]
    return [tuple(range(base + first, base + first + group)) for first in range(0, seeds, group)]


def plan(experiment: Experiment, opts: Dict[str, object], overrides: Sequence[str], tasks: Sequence[str],
         chosen: Sequence[str], out: Path) -> Tuple[List[Cell], List[Tuple[int, str]]]:
    """The cells of the selection (`-> cells, [(index, why skipped)]`): one per (task, entry), or
    with `SEED_GROUP=k` one per group of k seeds, each training `SEED=<its first> SEEDS=k` in a
    run directory of its own."""
    from imap_jax import VARIANTS, split_keys

    labels = dict(experiment.entries)
    cells, skipped = [], []
    base = int(split_keys(overrides, ("seed",))[0].get("seed", 0))
    groups = seed_groups(opts["seeds"], int(opts.get("seed_group", 0)), base)
    units = [(t, a, g, seeds) for t in tasks for a in chosen for g, seeds in enumerate(groups)]
    for index, (task, label, group, seeds) in enumerate(units):
        entry = labels[label]
        algo = next(o.split("=", 1)[1] for o in entry if o.startswith("ALGO="))
        llm_url_given = any(o.startswith(LLM_URL_VAR + "=") for o in overrides)
        if algo not in VARIANTS:
            skipped.append((index, f"{task} {label}: ALGO={algo} is not registered, skipped"))
        elif "JUDGE=llm" in entry and not (llm_url_given or os.environ.get(LLM_URL_VAR)):
            skipped.append((index, f"{task} {label}: skipped, JUDGE=llm needs {LLM_URL_VAR} "
                                   f"(an OpenAI-compatible server, see docs/judges.md)"))
        else:   # a seed group trains its own seeds in a run directory of its own
            group_keys = (f"SEED={seeds[0]}", f"SEEDS={len(seeds)}") if seeds else ()
            suffix = f"_seeds{seeds[0]}-{seeds[-1]}" if seeds else ""
            config = (*_budget_overrides(opts["budget"], task, opts["seeds"]), *entry, *overrides, *group_keys)
            cells.append(Cell(index, task, label, config, str(out / "runs" / f"{task}_{label}{suffix}"), seeds, group))
    return cells, skipped


def cell_state(cell: Cell, results: Results, budget: Dict[str, object]) -> str:
    """done (in results.json or cell.json), partial (checkpoints to resume from) or new."""
    from imap_jax import CKPT_DIR

    run_dir = Path(cell.run_dir)
    if results.done(cell.task, cell.label, cell.seeds) or finished_rows(run_dir, budget) is not None:
        return "done"
    ckpt = run_dir / CKPT_DIR
    return "partial" if ckpt.exists() and any(ckpt.iterdir()) else "new"


def _seeds_text(cell: Cell) -> str:
    return f" seeds {cell.seeds[0]}-{cell.seeds[-1]}" if cell.seeds else ""


def _flag(opts: Dict[str, object], key: str) -> bool:
    return str(opts.get(key, "false")).lower() in ("1", "true", "yes")


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in EXPERIMENTS:
        print(__doc__)
        print(f"experiments: {', '.join(EXPERIMENTS)}")
        return 0 if not argv else 2
    experiment = EXPERIMENTS[argv[0]]
    opts, overrides = parse(argv[1:])
    seeds, episodes = {"full": (FULL_SEEDS, FULL_EVAL_EPISODES), "cpu": (CPU_SEEDS, CPU_EVAL_EPISODES),
                       "reduced": (REDUCED_SEEDS, REDUCED_EVAL_EPISODES)}[opts["budget"]]
    opts["seeds"] = int(opts.get("seeds", seeds))
    opts["eval_episodes"] = int(opts.get("eval_episodes", episodes))
    opts["overrides"] = overrides
    tasks = opts["envs"].split(",") if "envs" in opts else list(experiment.tasks)
    labels = dict(experiment.entries)
    chosen = opts["algos"].split(",") if "algos" in opts else list(labels)
    unknown = [t for t in tasks if t not in experiment.tasks] + [a for a in chosen if a not in labels]
    if unknown:
        print(f"error: {', '.join(unknown)} not in experiment {experiment.name} "
              f"(tasks {', '.join(experiment.tasks)}; entries {', '.join(labels)})", file=sys.stderr)
        return 2
    cluster = str(opts.get("cluster", "")).lower()
    if cluster not in ("", "none", "ray"):
        print(f"error: CLUSTER={opts['cluster']} is unknown; use CLUSTER=ray", file=sys.stderr)
        return 2
    try:
        group = int(opts.get("seed_group", 0))
    except ValueError:
        group = -1
    if group < 0 or (group and opts["seeds"] % group):
        print(f"error: SEED_GROUP={opts['seed_group']} must divide SEEDS={opts['seeds']} (0 = one cell "
              f"per entry)", file=sys.stderr)
        return 2
    opts["seed_group"] = group
    out = Path(opts.get("out", "runs/experiments")) / f"{experiment.name}_{opts['budget']}"
    results_path = out / "results.json"
    restart = _flag(opts, "restart")
    budget = {"name": opts["budget"], "seeds": opts["seeds"], "eval_episodes": opts["eval_episodes"],
              "overrides": overrides}
    cells, skipped = plan(experiment, opts, overrides, tasks, chosen, out)
    if "cell" in opts:
        try:
            wanted = {int(i) for i in str(opts["cell"]).split(",")}
        except ValueError:
            print(f"error: CELL={opts['cell']}: give cell indices (LIST=true prints them)", file=sys.stderr)
            return 2
        known = {c.index for c in cells} | {i for i, _ in skipped}
        if wanted - known:
            print(f"error: CELL={opts['cell']}: this selection has cells 0-{len(known) - 1} "
                  f"(LIST=true prints them)", file=sys.stderr)
            return 2
        cells = [c for c in cells if c.index in wanted]
        skipped = [(i, why) for i, why in skipped if i in wanted]
    for _, why in skipped:
        print(f"[{experiment.name}] {why}", file=sys.stderr if _flag(opts, "list") else sys.stdout)
    command = "python -m experiments.run " + " ".join(argv)
    results = Results(results_path, experiment, opts, command, restart)
    if _flag(opts, "list"):
        # one line per cell: index, task, entry, state, the command that runs it alone
        for cell in cells:
            print(cell.index, cell.task, cell.label, "new" if restart else cell_state(cell, results, budget),
                  cell_command(experiment.name, opts, argv[1:], cell), sep="\t")
        return 0
    out.mkdir(parents=True, exist_ok=True)
    code = code_version()   # the code that trains this invocation's entries

    todo = []
    for cell in cells:
        if not restart and results.done(cell.task, cell.label, cell.seeds):
            print(f"[{experiment.name}] {cell.task} {cell.label}{_seeds_text(cell)}: already in {results_path}, skipped")
            continue
        rows = None if restart else finished_rows(Path(cell.run_dir), budget)
        if rows is not None:   # finished by an earlier process that died before recording it
            print(f"[{experiment.name}] {cell.task} {cell.label}: finished earlier ({CELL_FILE}), recorded")
            results.record(rows)
            continue
        todo.append(cell)

    def finished(cell: Cell, rows: List[Dict[str, object]]) -> None:
        results.record(rows)
        finals = [r["final"] for r in rows]
        print(f"[{experiment.name}] {cell.task} {cell.label}: final {np.mean(finals):.2f} ± {np.std(finals):.2f} "
              f"({rows[0]['wall_s']} s, {rows[0]['env_steps_per_s']} env steps/s)", flush=True)

    failed: List[Tuple[Cell, str]] = []
    if cluster == "ray" and todo:
        from experiments import cluster as ray_cluster

        try:
            failed = ray_cluster.run_cells(
                todo, finished, eval_episodes=opts["eval_episodes"], code=code, budget=budget,
                reuse=not restart, cpus=float(opts.get("cell_cpus", 1)), gpus=float(opts.get("cell_gpus", 0)),
                retries=int(opts.get("retries", ray_cluster.RETRIES)), name=experiment.name)
        except ray_cluster.ClusterError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
    else:
        for cell in todo:
            print(f"[{experiment.name}] {cell.task} {cell.label}: training "
                  f"{_seeds_text(cell).strip() or str(opts['seeds']) + ' seeds'} ({opts['budget']})", flush=True)
            finished(cell, run_cell(cell, opts["eval_episodes"], code, budget, reuse=not restart))
    results.record()
    if results.runs:
        print((out / "table.md").read_text())
    else:
        print(f"[{experiment.name}] nothing ran.")
    if failed:
        print(f"[{experiment.name}] {len(failed)} cell(s) failed; rerun the same command to retry them "
              "(finished cells are skipped):", file=sys.stderr)
        for cell, why in failed:
            print(f"  {cell.index} {cell.task} {cell.label}: {why}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
