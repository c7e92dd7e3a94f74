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
with per-episode returns, win rates in %, and the absolute metrics; `marl_eval_json`).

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
    return [100.0 * float(np.mean(won))]


def _marl_eval_run(run: Run, combat: bool) -> Dict[str, Dict[str, object]]:
    """One run's `step_<k>` entries (step_count and metrics) and, last, `absolute_metrics`.

    With per-episode scores (`eval_returns`, `eval_won`, `absolute_*`, written by experiments/run.py)
    the lists hold every evaluation episode's return and the win rate in % (one element, as
    marl-eval asks for a rate); older results only have the per-seed mean `curve` / `final`,
    which become one-element lists of the return (MaMuJoCo) or win rate (combat)."""
    steps = [int(x) for x in run.get("steps", [])]
    out: Dict[str, Dict[str, object]] = {}
    if "eval_returns" in run:
        for k, step in enumerate(steps):
            entry: Dict[str, object] = {"step_count": step,
                                        RETURN_METRIC: [float(x) for x in run["eval_returns"][k]]}
            if "eval_won" in run:
                entry[WIN_RATE_METRIC] = _win_rate(run["eval_won"][k])
            out[f"step_{k}"] = entry
        absolute: Dict[str, object] = {RETURN_METRIC: [float(x) for x in run["absolute_returns"]]}
        if "absolute_won" in run:
            absolute[WIN_RATE_METRIC] = _win_rate(run["absolute_won"])
    else:
        metric = WIN_RATE_METRIC if combat else RETURN_METRIC
        for k, (step, value) in enumerate(zip(steps, run.get("curve", []))):
            out[f"step_{k}"] = {"step_count": step, metric: [float(value)]}
        absolute = {metric: [float(run["final"])]}
    out[ABSOLUTE] = absolute
    return out


def marl_eval_json(runs: Sequence[Run]) -> Dict[str, Dict[str, Dict[str, Dict[str, object]]]]:
    """The raw-data layout of instadeepai/marl-eval: environment -> task -> algorithm ->
    `seed_<s>` -> `step_<k>` {step_count, metric: [values]} ..., then `absolute_metrics`.
    Names are lower case (marl-eval lower-cases them). Pass `metrics_to_normalize=["episode_return"]`
    to its `data_process_pipeline`."""
    out: Dict[str, Dict[str, Dict[str, Dict[str, object]]]] = {}
    for run in sorted(runs, key=lambda r: (str(r["env"]), str(r["algo"]), int(r["seed"]))):
        task, algo = str(run["env"]).lower(), str(run["algo"]).lower()
        env = _marl_eval_env(task)
        runs_of = out.setdefault(env, {}).setdefault(task, {}).setdefault(algo, {})
        runs_of[f"seed_{int(run['seed'])}"] = _marl_eval_run(run, env == "combat_grid")
    return out


def write_report(results_path: Path, out_dir: Path | None = None, reps: int = 2000) -> Dict[str, Path]:
    """Write table.md, curves.png, boxes.png and marl_eval.json for one results file; return
    their paths."""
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
    marl_eval = out_dir / MARL_EVAL_FILE
    marl_eval.write_text(json.dumps(marl_eval_json(runs), indent=1))
    return {
        "table": table,
        "curves": plot_curves(runs, out_dir / "curves.png"),
        "boxes": plot_boxes(runs, out_dir / "boxes.png"),
        "marl_eval": marl_eval,
    }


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
