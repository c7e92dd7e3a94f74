"""Merge one experiment's results from several processes, machines or sessions into one file.

    python -m experiments.merge DEST SRC [SRC ...]     # results.json files, or the folders holding them

An experiment's entries can run in separate processes (`experiments.run ... ENVS=a ALGOS=x
OUT=<dir_a>`, another with `OUT=<dir_b>`, ...), each writing its own `results.json`. This adds the
runs of every SRC to DEST (created if missing) and rewrites DEST's report beside it (`table.md`
with the paper's numbers, `curves.png`, `boxes.png`, `marl_eval.json`, as `experiments.run` does):

- every file must hold the same experiment and budget (name, seeds, evaluation episodes, Config
  overrides), else nothing is written and the difference is named;
- a (task, entry) of a SRC replaces that (task, entry) in DEST, all its seeds (later SRC wins);
- each run keeps where it came from: the `date`, `machine`, `command` and `code` (commit)
  `experiments.run` recorded for it (a run of an older file without them takes its file's
  top-level ones, which name only the file's last writer);
  DEST's top-level `date` (sorted) and `machine` list the distinct values of its runs;
- paths are not carried over: a run directory is written relative to its file's OUT
  (`<OUT>/combat_cpu/runs/...`) and `OUT=` in a command becomes `OUT=<out>`.

    python -m experiments.merge --shared-entries DEST SRC [SRC ...]

also takes SRC files of *another* experiment (same budget), but only their (task, entry) runs
that DEST's experiment defines the same way: an entry of the same name with the same Config
overrides in both experiments (`experiments.run.EXPERIMENTS`), on a task DEST's experiment lists.
So the entries a question's experiment shares with a table (e.g. `pref_gamma`'s `imap` is
`mamujoco`'s `imap`) join the table without being trained twice; every other run of such a file
is left out, and each file's taken and left entries are printed. Each run keeps its own
`command`, which names the experiment that trained it.
"""
from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

OUT_MARK = "<OUT>"
PROVENANCE = ("date", "machine", "command")   # per-run copies of their file's top-level fields
MATCH = ("name", "seeds", "eval_episodes", "overrides")   # budget fields every file must share


class MergeError(ValueError):
    """The files cannot be merged (a different experiment or budget, or not a results file)."""


def _load(path: Path) -> Dict:
    """`report.load` (every run has the fields the report needs), failures as MergeError."""
    from experiments import report

    try:
        results = report.load(path)
    except (OSError, ValueError) as err:   # ValueError: bad JSON or a run lacking fields
        raise MergeError(f"{path}: not a readable results.json ({err})") from err
    if not isinstance(results, dict) or not isinstance(results.get("runs"), list):
        raise MergeError(f"{path}: no 'runs' list, not a results.json written by experiments.run")
    return results


def scrub_command(command: str) -> str:
    """`OUT=<a path>` -> `OUT=<out>` (a command names no machine's folders); a placeholder
    already there (`OUT=<...>`) is kept."""
    return re.sub(r"\bOUT=(?!<)\S+", "OUT=<out>", command)


def relative_run_dir(run_dir: str, results_path: Path) -> str:
    """A run directory under the file's OUT (`OUT/<name>_<budget>/runs/x`) as `<OUT>/<name>_<budget>/runs/x`;
    one given already that way is kept; any other becomes `<OUT>/.../<its last two parts>`."""
    if run_dir.startswith(OUT_MARK):
        return run_dir
    out = Path(results_path).resolve().parent.parent
    try:
        return f"{OUT_MARK}/{Path(run_dir).resolve().relative_to(out).as_posix()}"
    except ValueError:
        return f"{OUT_MARK}/.../{'/'.join(Path(run_dir).parts[-2:])}"


def _with_provenance(runs: Sequence[Dict], results: Dict, path: Path) -> List[Dict]:
    out = []
    for run in runs:
        run = dict(run)
        for key in PROVENANCE:
            if key not in run and key in results:
                run[key] = results[key]
        if "command" in run:
            run["command"] = scrub_command(run["command"])
        if "run_dir" in run:
            run["run_dir"] = relative_run_dir(str(run["run_dir"]), path)
        out.append(run)
    return out


def _distinct(values) -> str:
    return "; ".join(dict.fromkeys(str(v) for v in values if v))


def experiment_of(results: Dict):
    """The `experiments.run.Experiment` a results file was written by (its `experiment` field
    starts with the name), or None for a name `experiments.run` does not define."""
    from experiments.run import experiment_named

    return experiment_named(results.get("experiment", ""))


def shared_runs(results: Dict, path: Path, into: Dict) -> Tuple[List[Dict], List[str], List[str]]:
    """The runs of `results` (another experiment's file) that `into`'s experiment defines the same
    way: `-> (runs, taken entry names, left entry names)`; MergeError when either experiment is
    unknown or no run is shared."""
    mine, theirs = experiment_of(results), experiment_of(into)
    if mine is None or theirs is None:
        raise MergeError(f"{path}: experiment {results.get('experiment')!r} or {into.get('experiment')!r} "
                         "is not one experiments.run defines; --shared-entries needs both")
    target = dict(theirs.entries)
    shared = {name for name, overrides in mine.entries if target.get(name) == overrides}
    runs = [r for r in results["runs"] if r["algo"] in shared and r["env"] in theirs.tasks]
    taken = sorted({f"{r['env']}/{r['algo']}" for r in runs})
    left = sorted({f"{r['env']}/{r['algo']}" for r in results["runs"]} - set(taken))
    if not runs:
        raise MergeError(f"{path}: no (task, entry) of experiment {mine.name!r} is one of {theirs.name!r}'s "
                         "(same entry name, same Config overrides, one of its tasks)")
    return runs, taken, left


def merge(dest: Optional[Dict], dest_path: Path, sources: Sequence[Path], shared_entries: bool = False,
          log=None) -> Dict:
    """`-> the merged results dict` (pure: reads the SRC files, writes nothing). With
    `shared_entries`, a SRC of another experiment gives only the runs `shared_runs` keeps (each
    file's taken and left entries go to `log(line)`)."""
    parts = [(Path(p), _load(p)) for p in sources]
    if not parts:
        raise MergeError("no SRC results.json given")
    base = dest if dest is not None else parts[0][1]
    for i, (path, results) in enumerate(parts):
        mine, theirs = results.get("budget", {}), base.get("budget", {})
        for key in MATCH:
            if mine.get(key) != theirs.get(key):
                raise MergeError(f"{path}: budget {key} = {mine.get(key)!r}, not {theirs.get(key)!r} "
                                 "(only runs of one budget go in one table)")
        if results.get("experiment") != base.get("experiment"):
            if not shared_entries:
                raise MergeError(f"{path}: experiment {results.get('experiment')!r}, not {base.get('experiment')!r} "
                                 "(--shared-entries takes the entries two experiments share)")
            runs, taken, left = shared_runs(results, path, base)
            parts[i] = (path, dict(results, runs=runs))
            if log is not None:
                log(f"{path}: took {', '.join(taken)}" + (f"; left {', '.join(left)}" if left else ""))
    from experiments.run import replace_entries

    runs = _with_provenance(dest["runs"], dest, dest_path) if dest is not None else []
    for path, results in parts:
        runs = replace_entries(runs, _with_provenance(results["runs"], results, path))
    merged = {key: base[key] for key in ("experiment", "budget") if key in base}
    merged["command"] = scrub_command(str(base.get("command", "")))
    merged["machine"] = _distinct(r.get("machine") for r in runs)
    merged["date"] = _distinct(sorted(str(r["date"]) for r in runs if r.get("date")))
    merged["runs"] = runs
    return merged


def _results_file(arg: str) -> Path:
    """`arg` as given when it names a .json file, else `<arg>/results.json` (a folder, existing or
    not: `experiments.merge experiments/results/x <OUT>/x` writes x/results.json, not a file x)."""
    path = Path(arg)
    return path if path.suffix == ".json" else path / "results.json"


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    shared = "--shared-entries" in argv
    argv = [a for a in argv if a != "--shared-entries"]
    if len(argv) < 2 or argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0 if argv[:1] in (["-h"], ["--help"]) else 2
    # a folder (an experiment's own, or an empty one to fill) means its results.json
    dest_path, sources = _results_file(argv[0]), [_results_file(p) for p in argv[1:]]
    try:
        dest = _load(dest_path) if dest_path.exists() else None
        merged = merge(dest, dest_path, sources, shared_entries=shared, log=print)
    except MergeError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    from experiments.run import write_results_file

    dest_path.parent.mkdir(parents=True, exist_ok=True)
    write_results_file(dest_path, merged)
    pairs = len({(r["env"], r["algo"]) for r in merged["runs"]})
    print(f"{dest_path}: {len(merged['runs'])} runs, {pairs} (task, entry) pairs")
    print((dest_path.parent / "table.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
