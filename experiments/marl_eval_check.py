"""marl-eval's own pipeline, unmodified, on a `marl_eval*.json` written by `experiments/report.py`.

    python -m experiments.marl_eval_check experiments/results/mamujoco_cpu5/marl_eval.json
    python -m experiments.marl_eval_check FILE --plots DIR [--figures aggregate] [--metric win_rate]

What an outside user of instadeepai/marl-eval (`id-marl-eval` 0.0.4, installed `--no-deps`:
requirements/nodeps.txt) runs, as its README gives it: `DiagnoseData(raw).check_data()`,
`data_process_pipeline`, then `create_matrices_for_rliable` for every environment in the file.
Any of them failing (its diagnosis reporting an invalid environment, the pipeline returning the
raw data after printing an error, a KeyError) stops with the reason. `--plots DIR` adds its
`aggregate_scores` and `sample_efficiency_curves` figures (`<file>.<env>.<metric>.aggregate.png`,
`<file>.<env>.<metric>.sample_efficiency.png`, and marl-eval's own csv of the aggregate scores,
rows median, IQM, mean, optimality gap) and prints the scores marl-eval reports ("value [95%
CI]", on min-max normalised returns). Its aggregate scores take 50,000 bootstrap resamples
(about 5 minutes for 5 algorithms x 4 tasks x 3 seeds on a loaded 2-core CPU).

marl-eval's conventions, which these figures inherit: returns are min-max normalised per task
over every run, step and episode in the file (so the numbers depend on what the file holds);
the sample-efficiency x axis is `k * mean evaluation interval`, from 0.
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

RETURN_METRIC = "episode_return"


class MarlEvalError(RuntimeError):
    """marl-eval's pipeline does not take the file as it is."""


def default_normalize(raw: Dict) -> List[str]:
    """`["episode_return"]` when every step of every run reports it (marl-eval normalises it per
    task), else nothing."""
    for tasks in raw.values():
        for algos in tasks.values():
            for runs in algos.values():
                for steps in runs.values():
                    if any(RETURN_METRIC not in metrics for metrics in steps.values()):
                        return []
    return [RETURN_METRIC]


def run_pipeline(raw: Dict, metrics_to_normalize: Optional[Sequence[str]] = None):
    """marl-eval's diagnosis, `data_process_pipeline` and `create_matrices_for_rliable` (each
    environment) on `raw` (not modified); `-> (processed, {env: (metric matrices, sample
    efficiency tensors)})`. Raises MarlEvalError where marl-eval does not take the file."""
    from marl_eval.utils.data_processing_utils import create_matrices_for_rliable, data_process_pipeline
    from marl_eval.utils.diagnose_data_errors import DiagnoseData

    normalize = list(default_normalize(raw) if metrics_to_normalize is None else metrics_to_normalize)
    if not raw:
        raise MarlEvalError("the file holds no environment")
    diagnosis = DiagnoseData(copy.deepcopy(raw)).check_data()
    bad = {env: [k for k, ok in checks.items() if not ok] for env, checks in diagnosis.items()}
    bad = {env: keys for env, keys in bad.items() if keys}
    if bad:
        raise MarlEvalError(f"marl-eval's DiagnoseData finds these invalid: {bad}")
    processed = data_process_pipeline(raw_data=copy.deepcopy(raw), metrics_to_normalize=normalize)
    if "extra" not in processed:   # it prints the error and returns the raw data
        raise MarlEvalError("marl-eval's data_process_pipeline failed (its message is printed above)")
    matrices = {}
    for env in raw:
        try:
            matrices[env] = create_matrices_for_rliable(
                data_dictionary=copy.deepcopy(processed), environment_name=env,
                metrics_to_normalize=normalize)
        except Exception as err:   # what marl-eval raises: KeyError, ValueError, ...
            raise MarlEvalError(f"marl-eval's create_matrices_for_rliable({env!r}): {err!r}") from err
    return processed, matrices


FIGURES = ("aggregate", "sample_efficiency")


def plots(raw: Dict, out: Path, metric: str = RETURN_METRIC,
          metrics_to_normalize: Optional[Sequence[str]] = None, stem: str = "marl_eval",
          figures: Sequence[str] = FIGURES) -> Dict[str, Dict[str, object]]:
    """marl-eval's `aggregate_scores` and `sample_efficiency_curves` (`figures`) for every
    environment of `raw`, saved in `out` as `<stem>.<env>.<metric>.<figure>.png`; `-> {env:
    {"aggregate": {algo: {"IQM": "v [lo, hi]", ...}}, "final_iqm": {algo: last
    sample-efficiency IQM}, "files": [...]}}`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from marl_eval.plotting_tools.plotting import aggregate_scores, sample_efficiency_curves

    normalize = list(default_normalize(raw) if metrics_to_normalize is None else metrics_to_normalize)
    _, matrices = run_pipeline(raw, normalize)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    result: Dict[str, Dict[str, object]] = {}
    for env, (env_matrix, sample_efficiency) in matrices.items():
        base = out / f"{stem}.{env}.{metric}"
        res: Dict[str, object] = {"files": []}
        if "aggregate" in figures:
            fig, scores, _ = aggregate_scores(   # its scores come back as "value [lo, hi]" strings
                dictionary=env_matrix, metric_name=metric, metrics_to_normalize=normalize,
                tabular_results_file_path=str(out / f"{stem}.{env}.aggregate"))
            fig.savefig(f"{base}.aggregate.png", dpi=90, bbox_inches="tight")
            plt.close(fig)
            res["aggregate"] = scores
            res["files"] += [f"{base}.aggregate.png", str(out / f"{stem}.{env}.aggregate_{metric}.csv")]
        if "sample_efficiency" in figures:
            ax, iqm, _ = sample_efficiency_curves(
                dictionary=sample_efficiency, metric_name=metric, metrics_to_normalize=normalize)
            fig = getattr(ax, "figure", ax)   # rliable hands back its Axes, not a Figure
            fig.savefig(f"{base}.sample_efficiency.png", dpi=60, bbox_inches="tight")
            plt.close(fig)
            res["final_iqm"] = {a: float(v[-1]) for a, v in iqm.items()}
            res["files"].append(f"{base}.sample_efficiency.png")
        result[env] = res
    return result


def summary(matrices: Dict[str, Tuple[Dict, Dict]]) -> List[str]:
    """One line per environment: the matrices' shapes (runs x tasks, and x steps)."""
    lines = []
    for env, (env_matrix, sample_efficiency) in matrices.items():
        for metric, by_algo in env_matrix.items():
            algo, matrix = next(iter(by_algo.items()))
            steps = sample_efficiency[metric][algo].shape[-1]
            lines.append(f"{env} {metric}: {len(by_algo)} algorithms x {matrix.shape[0]} runs x "
                         f"{matrix.shape[1]} tasks, {steps} evaluation steps")
    return lines


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("files", type=Path, nargs="+", help="marl_eval*.json files")
    parser.add_argument("--plots", type=Path, default=None, help="folder for marl-eval's figures")
    parser.add_argument("--metric", default=RETURN_METRIC, help="metric of the figures")
    parser.add_argument("--figures", default=",".join(FIGURES), help="aggregate,sample_efficiency")
    args = parser.parse_args(argv)
    failed = 0
    for path in args.files:
        raw = json.loads(path.read_text())
        try:
            _, matrices = run_pipeline(raw)
        except MarlEvalError as err:
            print(f"{path}: FAILS: {err}")
            failed += 1
            continue
        print(f"{path}: marl-eval's pipeline runs")
        for line in summary(matrices):
            print("  " + line)
        if args.plots is not None:
            figures = [f for f in args.figures.split(",") if f]
            unknown = set(figures) - set(FIGURES)
            if unknown:
                raise SystemExit(f"--figures: {sorted(unknown)} unknown; use {', '.join(FIGURES)}")
            for env, res in plots(raw, args.plots, args.metric, stem=path.stem, figures=figures).items():
                for algo, scores in res.get("aggregate", {}).items():
                    print(f"  {env} {algo}: " + ", ".join(f"{k} {v}" for k, v in scores.items()))
                for algo, value in res.get("final_iqm", {}).items():
                    print(f"  {env} {algo}: last sample-efficiency IQM {value:.2f}")
                print("  " + ", ".join(res["files"]))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
