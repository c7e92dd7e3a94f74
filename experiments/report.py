"""Tables and figures from experiment results, in the paper's format and with rliable statistics.

Input: a results file (JSON) written by the experiment scripts:

    {"experiment": "mamujoco_table", "budget": {...}, "machine": "...", "command": "...",
     "runs": [{"env": "halfcheetah_2x3", "algo": "imap", "seed": 0, "final": 1234.5,
               "steps": [0, 1000, ...], "curve": [-3.2, 10.5, ...]}, ...]}

Output (next to it, or in `--out`): `table.md` (mean +- std per algorithm and task, as in the
paper's tables, and beside it the interquartile mean with a 95% stratified bootstrap confidence
interval from `rliable`), `curves.png` (learning curves, mean and std band over seeds, one panel
per task), `boxes.png` (final scores per algorithm, one panel per task) and `marl_eval.json`
(the raw-data layout of instadeepai/marl-eval: env -> task -> algorithm -> seed_<s> -> step_<k>
with per-episode returns, win rates in [0, 1], and the absolute metrics), with one more
`marl_eval.<set>.json` per further set marl-eval takes as it is and `marl_eval.md` saying what
each holds (`marl_eval_files`; `experiments.marl_eval_check` runs marl-eval's pipeline on them).

    python -m experiments.report runs/mamujoco_table/results.json
"""
from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path
from typing import Dict, List, Sequence, Tuple

import numpy as np

Run = Dict[str, object]


def load(path: Path) -> Dict[str, object]:
    """Read a results file and check every run has the fields the report needs."""
    results = json.loads(Path(path).read_text())
    for i, run in enumerate(results.get("runs", [])):
        missing = {"env", "algo", "seed", "final"} - set(run)
        if missing:
            raise ValueError(f"run {i} in {path} lacks {sorted(missing)}")
    return results


def final_scores(runs: Sequence[Run]) -> Dict[Tuple[str, str], np.ndarray]:
    """`{(algo, env): [num_seeds]}` final scores, seeds in ascending order."""
    grouped: Dict[Tuple[str, str], List[Tuple[int, float]]] = defaultdict(list)
    for run in runs:
        grouped[(str(run["algo"]), str(run["env"]))].append((int(run["seed"]), float(run["final"])))
    return {k: np.array([s for _, s in sorted(v)]) for k, v in grouped.items()}


def _ordered(runs: Sequence[Run], field: str) -> List[str]:
    seen: Dict[str, None] = {}
    for run in runs:
        seen.setdefault(str(run[field]), None)
    return list(seen)


def iqm_with_ci(scores: np.ndarray, reps: int = 2000, seed: int = 0) -> Tuple[float, float, float]:
    """Interquartile mean of `[num_seeds]` scores and its 95% stratified bootstrap CI (rliable)."""
    from rliable import library as rly
    from rliable import metrics

    data = {"x": np.asarray(scores, np.float64).reshape(-1, 1)}
    point, interval = rly.get_interval_estimates(
        data, lambda s: np.array([metrics.aggregate_iqm(s)]), reps=reps,
        random_state=np.random.RandomState(seed),
    )
    return float(point["x"][0]), float(interval["x"][0, 0]), float(interval["x"][1, 0])


def markdown_table(runs: Sequence[Run], reps: int = 2000, digits: int = 1) -> str:
    """Rows = tasks, columns = algorithms: `mean +- std` and `IQM [lo, hi]` (95% CI)."""
    scores = final_scores(runs)
    algos, envs = _ordered(runs, "algo"), _ordered(runs, "env")
    fmt = f"{{:.{digits}f}}"
    header = "| task | " + " | ".join(algos) + " |"
    rule = "|---" * (len(algos) + 1) + "|"
    mean_rows, iqm_rows = [header, rule], [header, rule]
    for env in envs:
        cells_mean, cells_iqm = [], []
        for algo in algos:
            s = scores.get((algo, env))
            if s is None or s.size == 0:
                cells_mean.append("-")
                cells_iqm.append("-")
                continue
            cells_mean.append(f"{fmt.format(s.mean())} ± {fmt.format(s.std())}")
            point, lo, hi = iqm_with_ci(s, reps=reps)
            cells_iqm.append(f"{fmt.format(point)} [{fmt.format(lo)}, {fmt.format(hi)}]")
        mean_rows.append(f"| {env} | " + " | ".join(cells_mean) + " |")
        iqm_rows.append(f"| {env} | " + " | ".join(cells_iqm) + " |")
    n_seeds = max((s.size for s in scores.values()), default=0)
    return (
        f"Mean ± std over {n_seeds} seeds (the paper's format):\n\n" + "\n".join(mean_rows)
        + "\n\nInterquartile mean [95% stratified bootstrap CI] (rliable):\n\n"
        + "\n".join(iqm_rows) + "\n"
    )


WIN_RATE_LABEL = "win rate (%)"


def _axis_label(runs: Sequence[Run], env: str, default: str) -> str:
    """The score's name on one task's panel: a win rate where the runs recorded wins (combat)."""
    if any(r["env"] == env and r.get("eval_won") is not None for r in runs):
        return WIN_RATE_LABEL
    return default


def _band(mean: np.ndarray, std: np.ndarray, rate: bool):
    """The +-std band of a curve; a win rate's band is clipped to [0, 100] (a rate cannot leave it)."""
    low, high = mean - std, mean + std
    return (np.clip(low, 0.0, 100.0), np.clip(high, 0.0, 100.0)) if rate else (low, high)


def algo_colors(runs: Sequence[Run]) -> Dict[str, str]:
    """`{algo: matplotlib colour}`, one per algorithm for every panel (a panel that lacks an
    algorithm does not shift the others' colours)."""
    return {algo: f"C{i % 10}" for i, algo in enumerate(_ordered(runs, "algo"))}


def plot_curves(runs: Sequence[Run], out: Path, ylabel: str = "episode return") -> Path:
    """Learning curves: mean over seeds with a +-std band, one panel per task, one legend above
    them for every algorithm, each in the same colour in every panel (`curves_figure`)."""
    import matplotlib.pyplot as plt

    fig = curves_figure(runs, ylabel)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def curves_figure(runs: Sequence[Run], ylabel: str = "episode return"):
    """The matplotlib figure of `plot_curves` (not saved, not closed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs, algos = _ordered(runs, "env"), _ordered(runs, "algo")
    colors = algo_colors(runs)
    fig, axes = plt.subplots(1, len(envs), figsize=(4.5 * len(envs), 3.4 + 0.25 * (len(algos) > 4)),
                             squeeze=False)
    handles = {}
    for ax, env in zip(axes[0], envs):
        label = _axis_label(runs, env, ylabel)
        for algo in algos:
            curves = [r for r in runs if r["env"] == env and r["algo"] == algo and r.get("curve")]
            if not curves:
                continue
            length = min(len(r["curve"]) for r in curves)
            steps = np.asarray(curves[0]["steps"][:length], np.float64)
            ys = np.stack([np.asarray(r["curve"][:length], np.float64) for r in curves])
            mean, std = ys.mean(0), ys.std(0)
            handles[algo], = ax.plot(steps, mean, label=algo, color=colors[algo])
            ax.fill_between(steps, *_band(mean, std, label == WIN_RATE_LABEL), alpha=0.2, color=colors[algo])
        ax.set_title(env)
        ax.set_xlabel("env steps")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    present = [a for a in algos if a in handles]
    ncol = min(len(present), max(1, 3 * len(envs)))
    fig.legend([handles[a] for a in present], present, loc="upper center", ncol=ncol, fontsize=8,
               frameon=False)
    rows = -(-len(present) // ncol) if present else 0
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.07 * rows))
    return fig


def plot_boxes(runs: Sequence[Run], out: Path, ylabel: str = "final score") -> Path:
    """Box plots of final scores per algorithm, one panel per task."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scores = final_scores(runs)
    envs, algos = _ordered(runs, "env"), _ordered(runs, "algo")
    fig, axes = plt.subplots(1, len(envs), figsize=(4.5 * len(envs), 3.4), squeeze=False)
    for ax, env in zip(axes[0], envs):
        present = [a for a in algos if (a, env) in scores]
        ax.boxplot([scores[(a, env)] for a in present])
        ax.set_xticks(range(1, len(present) + 1), present, rotation=30, fontsize=8)
        ax.set_title(env)
        ax.set_ylabel(_axis_label(runs, env, ylabel))
        ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


# -- marl-eval (instadeepai/marl-eval) ------------------------------------------------------------

MARL_EVAL_FILE = "marl_eval.json"
MARL_EVAL_MORE = "marl_eval.{}.json"   # a further consistent set (`marl_eval_files`)
MARL_EVAL_MD = "marl_eval.md"          # what each of them holds
ALL_STEPS = "all_steps"
MARL_EVAL_ENVS = {"envs.mamujoco": "mamujoco", "envs.combat": "combat_grid", "envs.toy": "toy"}
RETURN_METRIC, WIN_RATE_METRIC = "episode_return", "win_rate"
ABSOLUTE = "absolute_metrics"


def _marl_eval_env(task: str) -> str:
    import envs

    try:
        return MARL_EVAL_ENVS.get(envs.family_of(task), "other")
    except envs.UnknownNameError:
        return "other"


def _win_rate(won: Sequence[float]) -> List[float]:
    """marl-eval's convention: a rate in [0, 1] (its profile thresholds and optimality gap assume
    it), one element. results.json, table.md and the plots keep the win rate in %."""
    return [float(np.mean(won))]


def _run_steps(run: Run) -> List[int]:
    """The env steps of a run's evaluations (`steps`; with per-seed means only, as many as its curve)."""
    steps = [int(x) for x in run.get("steps", [])]
    return steps if "eval_returns" in run else steps[:len(run.get("curve", []))]


def _marl_eval_run(run: Run, combat: bool, keep: Sequence[int] | None = None) -> Dict[str, Dict[str, object]]:
    """One run's `step_<k>` entries (step_count and metrics) and, last, `absolute_metrics`;
    `keep`: only the evaluations at these env steps (default all), numbered from step_0.

    With per-episode scores (`eval_returns`, `eval_won`, `absolute_*`, written by experiments/run.py)
    the lists hold every evaluation episode's return and the win rate in [0, 1] (one element, as
    marl-eval asks for a rate), and the absolute metric is the seed's best policy re-evaluated;
    older results only have the per-seed mean `curve` / `final`, which become one-element lists of
    the return (MaMuJoCo) or win rate (combat, % / 100), the absolute metric the final score."""
    steps = _run_steps(run)
    keep = set(steps if keep is None else keep)
    chosen = [(k, step) for k, step in enumerate(steps) if step in keep]
    out: Dict[str, Dict[str, object]] = {}
    if "eval_returns" in run:
        for i, (k, step) in enumerate(chosen):
            entry: Dict[str, object] = {"step_count": step,
                                        RETURN_METRIC: [float(x) for x in run["eval_returns"][k]]}
            if "eval_won" in run:
                entry[WIN_RATE_METRIC] = _win_rate(run["eval_won"][k])
            out[f"step_{i}"] = entry
        absolute: Dict[str, object] = {RETURN_METRIC: [float(x) for x in run["absolute_returns"]]}
        if "absolute_won" in run:
            absolute[WIN_RATE_METRIC] = _win_rate(run["absolute_won"])
    else:
        metric = WIN_RATE_METRIC if combat else RETURN_METRIC
        scale = 0.01 if combat else 1.0   # a win rate in % -> [0, 1]
        curve = run.get("curve", [])
        for i, (k, step) in enumerate(chosen):
            out[f"step_{i}"] = {"step_count": step, metric: [scale * float(curve[k])]}
        absolute = {metric: [scale * float(run["final"])]}
    out[ABSOLUTE] = absolute
    return out


def _cells(runs: Sequence[Run]) -> Dict[str, Dict[str, Dict[str, Dict[int, Run]]]]:
    """`{env: {task: {algo: {seed: run}}}}`, names lower case (marl-eval lower-cases them), tasks
    and algorithms in the order they first appear, seeds ascending."""
    out: Dict[str, Dict[str, Dict[str, Dict[int, Run]]]] = {}
    for run in runs:
        task, algo = str(run["env"]).lower(), str(run["algo"]).lower()
        out.setdefault(_marl_eval_env(task), {}).setdefault(task, {}).setdefault(algo, {})[int(run["seed"])] = run
    for tasks in out.values():
        for algos in tasks.values():
            for algo in algos:
                algos[algo] = dict(sorted(algos[algo].items()))
    return out


def _shared(sets) -> List:
    sets = list(sets)
    return sorted(set.intersection(*map(set, sets))) if sets else []


def _fmt_steps(steps: Sequence[int]) -> str:
    return f"{len(steps)} evaluation steps ({steps[0]:,} to {steps[-1]:,})" if steps else "no evaluation step"


def _block(cells: Dict[str, Dict[str, Dict[int, Run]]], tasks: Sequence[str], algos: Sequence[str],
           env: str, why: str) -> Tuple[Dict[str, object], str, List[int]] | None:
    """marl-eval's data for `tasks` x `algos` of one environment (every task has every algorithm),
    at the seeds and evaluation steps every one of those cells shares; `-> (data, description,
    steps)`, or None when no seed or no step is shared."""
    chosen = [cells[t][a] for t in tasks for a in algos]
    seeds = _shared(c.keys() for c in chosen)
    steps = _shared(_run_steps(c[s]) for c in chosen for s in seeds)
    if not seeds or not steps:
        return None
    combat = env == "combat_grid"
    data = {t: {a: {f"seed_{s}": _marl_eval_run(cells[t][a][s], combat, steps) for s in seeds}
                for a in algos} for t in tasks}
    longest = max(len(_run_steps(c[s])) for c in chosen for s in seeds)
    short = [f"{t}/{a} has {min(len(_run_steps(r)) for r in cells[t][a].values())}"
             for t in tasks for a in algos if any(len(_run_steps(r)) < longest for r in cells[t][a].values())]
    dropped_steps = "" if longest == len(steps) else (
        f", the steps every cell shares (the longest curve has {longest}; {', '.join(short)})")
    best = sum(all("absolute_returns" in c[s] for s in seeds) for c in chosen)
    absolute = (
        "the best policy re-evaluated on 10x the evaluation episodes" if best == len(chosen) else
        "the per-seed final score, and each step holds the seed's mean score, not every episode's "
        "(results without per-episode scores)" if best == 0 else
        f"the best policy re-evaluated in {best} cells, the per-seed final score in {len(chosen) - best}")
    seed_text = f"seeds {seeds[0]}-{seeds[-1]}" if seeds == list(range(seeds[0], seeds[-1] + 1)) else \
        "seeds " + ", ".join(map(str, seeds))
    more = [f"{t}/{a} has {len(cells[t][a])}" for t in tasks for a in algos if len(cells[t][a]) > len(seeds)]
    if more:
        seed_text += f" (the seeds every cell has; {', '.join(more)})"
    def count(n: int, what: str) -> str:
        return f"{n} {what}" + ("s" if n != 1 else "")

    text = (f"{env}: {count(len(tasks), 'task')} ({', '.join(tasks)}) x {count(len(algos), 'algorithm')} "
            f"({', '.join(algos)}) x "
            f"{seed_text}, {_fmt_steps(steps)}{dropped_steps}; absolute metric: {absolute}"
            + (f"; {why}" if why else ""))
    return data, text, steps


def marl_eval_files(runs: Sequence[Run]) -> Dict[str, Tuple[Dict[str, object], List[str]]]:
    """`{file name: (marl-eval raw data, [one line per environment saying what it holds])}`:
    files marl-eval's pipeline reads unmodified. It needs, within one environment, every task to
    hold the same algorithms and every run the same seeds and `step_<k>` (same step counts); so:

    - `marl_eval.json`: per environment every task, the algorithms present on every task, at the
      seeds and evaluation steps all those cells share (a cell with a shorter curve, e.g. a run
      resumed before the curve was kept across resumes, restricts the steps, not the table);
    - `marl_eval.<algos>.json`: algorithms present on some tasks only, on those tasks, beside every
      algorithm present on all of them (one file per set of tasks);
    - `marl_eval.all_steps.json`: when the shared steps are fewer than the longest curve's, the
      algorithms whose every cell has all of that curve's steps, at those steps.
    Nothing is filled in: what no file can hold consistently is left out, and said so."""
    files: Dict[str, Tuple[Dict[str, object], List[str]]] = {}

    def add(name: str, env: str, block) -> None:
        if block is not None:
            data, text, _ = block
            entry = files.setdefault(name, ({}, []))
            entry[0][env] = data
            entry[1].append(text)

    for env, cells in _cells(runs).items():
        tasks = list(cells)
        algos = list(dict.fromkeys(a for t in tasks for a in cells[t]))
        common = [a for a in algos if all(a in cells[t] for t in tasks)]
        partial = [a for a in algos if a not in common]
        why = ("left out: " + "; ".join(f"{a} (not on {', '.join(t for t in tasks if a not in cells[t])})"
                                        for a in partial)) if partial else ""
        main = _block(cells, tasks, common, env, why) if common else None
        add(MARL_EVAL_FILE, env, main)
        groups: Dict[Tuple[str, ...], List[str]] = {}
        for a in partial:
            groups.setdefault(tuple(t for t in tasks if a in cells[t]), []).append(a)
        for where, extra in groups.items():
            present = [a for a in algos if all(a in cells[t] for t in where)]
            add(MARL_EVAL_MORE.format("+".join(extra)), env,
                _block(cells, where, present, env, f"the tasks {', '.join(extra)} ran on, with every algorithm they all have"))
        if main is not None:
            longest = max((_run_steps(r) for t in tasks for a in common for r in cells[t][a].values()), key=len)
            full = [a for a in common if all(set(longest) <= set(_run_steps(r))
                                             for t in tasks for r in cells[t][a].values())]
            if full and len(longest) > len(main[2]):
                add(MARL_EVAL_MORE.format(ALL_STEPS), env, _block(
                    cells, tasks, full, env, "every step of the longest curve; left out: "
                    + ", ".join(a for a in common if a not in full) + " (cells without some of those steps)"))
    return files


def marl_eval_json(runs: Sequence[Run]) -> Dict[str, Dict[str, Dict[str, Dict[str, object]]]]:
    """`marl_eval.json`'s data (`marl_eval_files`): environment -> task -> algorithm ->
    `seed_<s>` -> `step_<k>` {step_count, metric: [values]} ..., then `absolute_metrics`.
    Names are lower case (marl-eval lower-cases them). Pass `metrics_to_normalize=["episode_return"]`
    to its `data_process_pipeline`."""
    return marl_eval_files(runs).get(MARL_EVAL_FILE, ({}, []))[0]


def marl_eval_section(files: Dict[str, Tuple[Dict[str, object], List[str]]]) -> str:
    """marl_eval.md: what each marl-eval file holds."""
    lines = ["# marl-eval files", "",
             "The results in instadeepai/marl-eval's raw-data layout (per-episode returns where the "
             "results have them, win rates as fractions in [0, 1]), one file per set that its "
             "pipeline takes as it is (within an environment every task has the same algorithms, "
             "every run the same seeds and evaluation steps); `python -m "
             "experiments.marl_eval_check <file>` runs it. Written by `experiments/report.py` from results.json:", ""]
    for name, (_, texts) in files.items():
        lines += [f"- `{name}`, {text}" for text in texts]
    return "\n".join(lines) + "\n"


def write_report(results_path: Path, out_dir: Path | None = None, reps: int = 2000) -> Dict[str, Path]:
    """Write table.md, curves.png, boxes.png and the marl-eval files (`write_marl_eval`) for one
    results file; return their paths."""
    results = load(results_path)
    runs = results["runs"]
    out_dir = Path(out_dir or Path(results_path).parent)
    out_dir.mkdir(parents=True, exist_ok=True)
    header = [f"# {results.get('experiment', 'experiment')}", ""]
    for key in ("command", "machine", "budget", "date"):
        if key in results:
            header.append(f"- {key}: {json.dumps(results[key]) if isinstance(results[key], dict) else results[key]}")
    table = out_dir / "table.md"
    table.write_text("\n".join(header) + "\n\n" + markdown_table(runs, reps=reps))
    return {
        "table": table,
        "curves": plot_curves(runs, out_dir / "curves.png"),
        "boxes": plot_boxes(runs, out_dir / "boxes.png"),
        **write_marl_eval(runs, out_dir),
    }


def write_marl_eval(runs: Sequence[Run], out_dir: Path) -> Dict[str, Path]:
    """Write `marl_eval_files(runs)` and `marl_eval.md` (what each file holds) into `out_dir`,
    removing any `marl_eval.*.json` of an earlier report that is no longer one of them;
    `-> {"marl_eval": marl_eval.json, "marl_eval.<set>": ..., "marl_eval_md": marl_eval.md}`."""
    files = marl_eval_files(runs)
    out: Dict[str, Path] = {}
    for stale in [*out_dir.glob(MARL_EVAL_MORE.format("*")), out_dir / MARL_EVAL_FILE]:
        if stale.name not in files:
            stale.unlink(missing_ok=True)
    for name, (data, _) in files.items():
        path = out_dir / name
        path.write_text(json.dumps(data, indent=1))
        out["marl_eval" if name == MARL_EVAL_FILE else name[:-len(".json")]] = path
    md = out_dir / MARL_EVAL_MD
    md.write_text(marl_eval_section(files))
    out["marl_eval_md"] = md
    return out


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("results", type=Path, help="results.json written by an experiment")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: beside it)")
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap resamples")
    args = parser.parse_args(argv)
    paths = write_report(args.results, args.out, reps=args.reps)
    print(paths["table"].read_text())
    for name, path in paths.items():
        print(f"{name}: {path}")


if __name__ == "__main__":
    main()
