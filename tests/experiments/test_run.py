"""experiments/run.py without training: option parsing, budgets, the LLM skip, scores, and the
results -> report pipeline with the paper's numbers beside the measured ones."""
import json

import numpy as np
import pytest

from experiments import run


def test_parse_splits_experiment_options_from_config_overrides():
    opts, overrides = run.parse(["BUDGET=full", "ENVS=hopper_3x1", "LR=1e-4", "seeds=3"])
    assert opts == {"budget": "full", "envs": "hopper_3x1", "seeds": "3"}
    assert overrides == ["LR=1e-4"]
    with pytest.raises(SystemExit):
        run.parse(["BUDGET=huge"])


def test_budgets_follow_the_paper_for_full():
    full = run._budget_overrides("full", "halfcheetah_2x3", 5)
    assert "TOTAL_STEPS=10000000" in full and "SEEDS=5" in full
    assert "ACTOR=gru" not in full
    combat = run._budget_overrides("full", "zerg_10_vs_11", 5)
    assert "ACTOR=gru" in combat and "TOTAL_STEPS=10000000" in combat
    cpu = run._budget_overrides("cpu", "hopper_3x1", 3)
    assert cpu == ["SEEDS=3", "TOTAL_STEPS=1000000"]   # Appendix C defaults otherwise
    assert "ACTOR=gru" in run._budget_overrides("cpu", "protoss_5_vs_5", 3)
    reduced = run._budget_overrides("reduced", "protoss_5_vs_5", 2)
    assert "SEEDS=2" in reduced and any(o.startswith("TOTAL_STEPS=") for o in reduced)


def test_llm_entries_are_skipped_without_llm_url(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv(run.LLM_URL_VAR, raising=False)
    assert run.main(["judges", "ALGOS=imap_llm", f"OUT={tmp_path}"]) == 0
    out = capsys.readouterr().out
    assert out.count("JUDGE=llm needs LLM_URL") == 3 and "nothing ran" in out
    assert run.main(["judges", "ENVS=hopper_3x1", f"OUT={tmp_path}"]) == 2


def test_score_is_win_rate_on_combat_and_return_on_mamujoco():
    scores = {"return": np.array([[1.0, 3.0], [0.0, 0.0]]), "won": np.array([[1.0, 0.0], [1.0, 1.0]])}
    np.testing.assert_allclose(run.score_of(scores, "combat"), [50.0, 100.0])
    np.testing.assert_allclose(run.score_of(scores, "continuous"), [2.0, 0.0])


def test_results_and_table_carry_the_paper_numbers(tmp_path):
    rows = [{"env": "halfcheetah_2x3", "algo": algo, "seed": s, "final": 10.0 * s + i,
             "steps": [1, 2], "curve": [0.0, 10.0 * s + i]}
            for i, algo in enumerate(("sparse_mappo", "imap")) for s in range(3)]
    opts = {"budget": "reduced", "seeds": 3, "eval_episodes": 2, "overrides": []}
    path = tmp_path / "results.json"
    run.write_results(path, run.EXPERIMENTS["mamujoco"], opts, "make exp-mamujoco", rows)
    results = json.loads(path.read_text())
    assert results["budget"]["name"] == "reduced" and len(results["runs"]) == 6
    table = (tmp_path / "table.md").read_text()
    assert "10.0 ± 8.2" in table and "11.0 ± 8.2" in table     # measured mean ± std over seeds
    assert "1824.3 ± 181.5" in table and "3853.6 ± 359.0" in table   # the paper's
    assert (tmp_path / "curves.png").exists() and (tmp_path / "boxes.png").exists()


def test_keep_best_keeps_each_seeds_best_actor_and_episode_fields():
    best = {}
    run.keep_best(best, {"w": np.array([[1.0, 1.0], [1.0, 1.0]])}, np.array([5.0, 1.0]))
    run.keep_best(best, {"w": np.array([[2.0, 2.0], [2.0, 2.0]])}, np.array([3.0, 4.0]))
    np.testing.assert_array_equal(best["actor"]["w"], [[1.0, 1.0], [2.0, 2.0]])
    np.testing.assert_array_equal(best["score"], [5.0, 4.0])
    episodes = [{"return": np.array([[1.0, 2.0], [3.0, 4.0]]), "won": np.array([[0.0, 1.0], [1.0, 1.0]])}]
    absolute = {"return": np.arange(8.0).reshape(2, 4), "won": np.ones((2, 4))}
    fields = run.episode_fields(episodes, absolute, 1)
    assert fields == {"eval_returns": [[3.0, 4.0]], "absolute_returns": [4.0, 5.0, 6.0, 7.0],
                      "eval_won": [[1.0, 1.0]], "absolute_won": [1.0, 1.0, 1.0, 1.0]}


def test_eval_log_resumes_the_curve_and_the_best_actors_up_to_the_checkpoint(tmp_path):
    def actor(v):   # 2 seeds
        return {"w": np.full((2, 3), v), "b": np.full((2,), v)}

    log = run.EvalLog(tmp_path)
    log.clear()
    for it, score in ((1, [1.0, 5.0]), (2, [3.0, 2.0]), (3, [4.0, 9.0])):
        scores = {"return": np.full((2, 2), it, np.float64), "won": np.zeros((2, 2))}
        log.add(it, 10 * it, scores, np.array(score), actor(float(it)))
    (tmp_path / run.EVAL_FILE).write_text((tmp_path / run.EVAL_FILE).read_text() + '{"iteration": 4, "env')
    again = run.EvalLog(tmp_path)
    again.resume(2, lambda: actor(0.0))      # the checkpoint the resume starts from: iteration 2
    assert again.steps == [10, 20] and again.has(2) and not again.has(3)
    np.testing.assert_array_equal(again.curves(), [[1.0, 3.0], [5.0, 2.0]])
    assert [e["return"].shape for e in again.episodes()] == [(2, 2), (2, 2)]
    assert [p["iteration"] for p in map(json.loads, (tmp_path / run.EVAL_FILE).read_text().splitlines())] == [1, 2]
    # the best file holds every line written (iteration 3 included: the resumed run repeats it bitwise)
    np.testing.assert_array_equal(again.best["score"], [4.0, 9.0])
    np.testing.assert_array_equal(again.best["iteration"], [3, 3])
    np.testing.assert_array_equal(again.best["actor"]["w"], np.full((2, 3), 3.0))
    run.EvalLog(tmp_path).clear()            # a fresh run in the same folder starts an empty curve
    assert (tmp_path / run.EVAL_FILE).read_text() == "" and not (tmp_path / run.BEST_FILE).exists()


TOY = ["ALGO=sparse_mappo", "NUM_ENVS=4", "ROLLOUT_LEN=16", "MINIBATCH_SIZE=32", "EPOCHS=1", "HIDDEN=16",
       "ENV_EPISODE_LENGTH=8", "CHUNK_ITERS=1", "CKPT_EVERY=2", "CKPT_KEEP=3", "SEEDS=2", "TOTAL_STEPS=256"]


class Killed(Exception):
    """Stands in for the process dying."""


@pytest.mark.long
def test_a_killed_and_resumed_entry_keeps_every_evaluation_step(tmp_path, monkeypatch):
    """The evaluation curve survives a kill (issue 28): killed after evaluating iteration 3 (the
    last checkpoint is 2), the resumed cell has the 4 evaluation steps of an unbroken run, the
    repeated point equal to the first one; killed between the last checkpoint and its
    evaluation, the checkpoint is evaluated on resume. One compiled runner for every call."""
    import functools

    from imap_jax import host
    from imap_jax.config import parse_overrides

    runner = host.Runner(parse_overrides(["ENV=toy_continuous", *TOY]))
    real_run = host.run

    def run_killed_after(iteration, before_eval=False):
        def patched(*args, on_chunk, **kwargs):
            def chunk(state, done):
                if done == iteration and before_eval:
                    raise Killed
                on_chunk(state, done)
                if done == iteration:
                    raise Killed
            return real_run(*args, on_chunk=chunk, runner=runner, **kwargs)
        return patched

    run_dir = tmp_path / "toy"
    monkeypatch.setattr(host, "run", run_killed_after(3))
    with pytest.raises(Killed):
        run.train_entry("toy_continuous", "sparse_mappo", TOY, run_dir, 2)
    before = [json.loads(line) for line in (run_dir / run.EVAL_FILE).read_text().splitlines()]
    assert [p["iteration"] for p in before] == [1, 2, 3]
    monkeypatch.setattr(host, "run", functools.partial(real_run, runner=runner))
    rows = run.train_entry("toy_continuous", "sparse_mappo", TOY, run_dir, 2)
    assert [r["steps"] for r in rows] == [[64, 128, 192, 256]] * 2
    after = [json.loads(line) for line in (run_dir / run.EVAL_FILE).read_text().splitlines()]
    assert after[:3] == before                                # the repeated iteration 3 is bitwise the same
    assert all(len(r["eval_returns"]) == 4 and len(r["absolute_returns"]) == 20 for r in rows)
    assert all(r["absolute_step"] in r["steps"] for r in rows)
    # killed after the final checkpoint, before its evaluation: the resume evaluates it
    lines = (run_dir / run.EVAL_FILE).read_text().splitlines()
    (run_dir / run.EVAL_FILE).write_text("\n".join(lines[:3]) + "\n")
    again = run.train_entry("toy_continuous", "sparse_mappo", TOY, run_dir, 2)
    for a, b in zip(rows, again):
        for key in ("steps", "curve", "final", "eval_returns", "absolute_returns", "absolute_step"):
            assert a[key] == b[key], key


def test_rows_of_a_seed_group_replace_only_their_seeds():
    def row(algo, seed, group=None):
        r = {"env": "toy_discrete", "algo": algo, "seed": seed, "final": float(seed)}
        return r if group is None else {**r, run.SEED_GROUP_KEY: group}

    runs = [row("imap", 0, 1), row("imap", 1, 1), row("imap_ga", 0), row("imap_ga", 1)]
    new = run.replace_entries(runs, [{**row("imap", 1, 1), "final": 9.0}])
    assert [(r["algo"], r["seed"], r["final"]) for r in new] == [
        ("imap", 0, 0.0), ("imap_ga", 0, 0.0), ("imap_ga", 1, 1.0), ("imap", 1, 9.0)]
    # a group's rows drop the rows of their entry trained without groups (other draws of the seeds)
    assert [r["seed"] for r in run.replace_entries(runs, [row("imap_ga", 0, 1)]) if r["algo"] == "imap_ga"] == [0]
    # an entry trained without groups replaces all of its seeds, grouped or not
    assert [r["seed"] for r in run.replace_entries(runs, [row("imap", 0)]) if r["algo"] == "imap"] == [0]


def test_seed_groups_are_cells_of_their_own(tmp_path, capsys):
    """`SEED_GROUP=1 SEEDS=2`: each seed of an entry is a cell (its own run directory, SEED=s
    SEEDS=1), listed with the command that runs it alone; the merged results hold both seeds, each
    with the command that trained it; a rerun skips both; a group size that does not divide SEEDS
    is refused."""
    args = ["toy", "ENVS=toy_discrete", "ALGOS=sparse_mappo", "SEEDS=2", "SEED_GROUP=1", "EVAL_EPISODES=2",
            f"OUT={tmp_path}"]
    assert run.main(args + ["LIST=true"]) == 0
    listed = [line.split("\t") for line in capsys.readouterr().out.strip().splitlines()]
    assert [(c[0], c[3]) for c in listed] == [("0", "new"), ("1", "new")]
    assert listed[1][4].endswith("ENVS=toy_discrete ALGOS=sparse_mappo CELL=1") and "SEED_GROUP=1" in listed[1][4]
    assert run.main(args + ["CELL=1"]) == 0
    results = json.loads((tmp_path / "toy_reduced" / "results.json").read_text())
    assert [(r["seed"], r[run.SEED_GROUP_KEY]) for r in results["runs"]] == [(1, 1)]
    assert run.main(args) == 0   # seed 1 is done: only seed 0 trains
    out = capsys.readouterr().out
    assert "seeds 1-1: already in" in out and "training seeds 0-0" in out
    results = json.loads((tmp_path / "toy_reduced" / "results.json").read_text())
    assert sorted(r["seed"] for r in results["runs"]) == [0, 1]
    # each run names the command that trained it, not the file's last writer (two commands, one OUT)
    command = {r["seed"]: r["command"] for r in results["runs"]}
    assert command[1].endswith("CELL=1") and "CELL=" not in command[0]
    assert results["command"] == command[0]
    assert all(r["date"].endswith("UTC") and "CPU cores" in r["machine"] for r in results["runs"])
    runs = sorted(p.name for p in (tmp_path / "toy_reduced" / "runs").iterdir())
    assert runs == ["toy_discrete_sparse_mappo_seeds0-0", "toy_discrete_sparse_mappo_seeds1-1"]
    assert json.loads((tmp_path / "toy_reduced" / "runs" / runs[1] / "config.json").read_text())["seed"] == 1
    assert run.main(args + ["LIST=true"]) == 0
    assert [line.split("\t")[3] for line in capsys.readouterr().out.strip().splitlines()] == ["done", "done"]
    assert run.main(args[:-1] + ["SEED_GROUP=3", f"OUT={tmp_path}"]) == 2
