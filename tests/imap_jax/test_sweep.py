"""Vmapped hyperparameter sweeps (`imap_jax/sweep.py`): a grid x seeds trains in one compiled
call and slot (point, seed) equals the plain run of that point and seed; shape-changing keys
are refused before compiling; every variant traces with all sweepable keys traced."""
import json

import jax
import numpy as np
import pytest

from imap_jax import algorithms, cli, sweep
from imap_jax.config import ConfigError, parse_overrides
from imap_jax.train import Trainer

TINY = ["ENV=toy_continuous", "NUM_ENVS=4", "ROLLOUT_LEN=16", "MINIBATCH_SIZE=32", "EPOCHS=1", "HIDDEN=16",
        "RM_HIDDEN=16", "RM_STEPS=2", "RM_PAIRS=4", "ENV_EPISODE_LENGTH=8", "CHUNK_ITERS=2", "TOTAL_STEPS=128"]
SMALL = TINY + ["ALGO=sparse_mappo"]    # the smallest program that trains: the CLI test compiles it twice


@pytest.mark.long
def test_sweep_cli_trains_the_grid_and_each_slot_equals_its_own_run(tmp_path, capsys):
    args = ["sweep", *SMALL, "SEEDS=2", "LR=1e-3,3e-2", "ENT_COEF=0,0.05", f"OUT_DIR={tmp_path}"]
    assert cli.main(args) == 0
    run_dir = next(tmp_path.iterdir())
    summary = json.loads((run_dir / "summary.json").read_text())
    assert [r["point"] for r in summary["points"]] == [
        {"lr": 1e-3, "ent_coef": 0.0}, {"lr": 1e-3, "ent_coef": 0.05},
        {"lr": 3e-2, "ent_coef": 0.0}, {"lr": 3e-2, "ent_coef": 0.05}]
    assert all(len(r["final_return_per_seed"]) == 2 and r["finite"] for r in summary["points"])
    assert "| LR | ENT_COEF | final return |" in (run_dir / "table.md").read_text()
    assert (run_dir / "final_return.png").exists()
    lines = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [x["iteration"] for x in lines] == [1, 2] and len(lines[0]["train/episode_return_per_slot"]) == 8
    assert (run_dir / "config.json").exists() and json.loads((run_dir / "grid.json").read_text())["seeds"] == 2
    # slot 3 = point 1 (lr 1e-3, ent_coef 0.05), seed 1: the same actor as a plain run of that point
    import imap_jax

    swept = imap_jax.load_policy(run_dir, seed=3).params
    cfg = parse_overrides([*SMALL, "SEEDS=2", "LR=1e-3", "ENT_COEF=0.05"])
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), 2)
    state, _ = jax.jit(jax.vmap(Trainer(cfg).train))(keys)
    plain = jax.tree_util.tree_map(lambda x: x[1], state.params.actor)
    for a, b in zip(jax.tree_util.tree_leaves(swept), jax.tree_util.tree_leaves(plain)):
        np.testing.assert_allclose(a, b, rtol=2e-4, atol=2e-6)
    other = imap_jax.load_policy(run_dir, seed=5).params          # lr 3e-2: another actor
    assert not np.allclose(jax.tree_util.tree_leaves(other)[0], jax.tree_util.tree_leaves(swept)[0])


@pytest.mark.parametrize("arg, phrase", [("HIDDEN=16,32", "changes array shapes"),
                                         ("RM_TAU=0.1,1", "sweepable keys are LR"),
                                         ("LR=1e-3,-1", "must be positive")])
def test_sweep_refuses_keys_that_change_the_program(arg, phrase, capsys):
    assert cli.main(["sweep", *TINY, arg]) == 2
    assert phrase in capsys.readouterr().err


def test_every_variant_traces_with_every_sweepable_key_traced():
    """No sweepable key reaches a shape or a Python branch in any variant (trace only): one
    variant per reward source and policy loss (imap_ga shares imap's)."""
    sources = {(v.reward_source, v.policy_loss) for v in algorithms.VARIANTS.values()}
    chosen = ("imap", "sl_mappo", "online_ipl", "sparse_mappo", "dense_mappo")
    assert {(algorithms.VARIANTS[a].reward_source, algorithms.VARIANTS[a].policy_loss) for a in chosen} == sources
    for algo in chosen:
        cfg = parse_overrides([*TINY, f"ALGO={algo}", "JUDGE=rule"])
        points = sweep.grid_points(cfg, {k: [str(getattr(cfg, k) or 0.5)] for k in sweep.SWEEPABLE})
        runner = sweep.SweepRunner(cfg, points)
        state = jax.eval_shape(runner.init, runner.keys, runner.values)
        out_state, metrics = jax.eval_shape(jax.vmap(lambda s, v: runner._chunk(s, v, 1)), state, runner.values)
        assert metrics["finite"].shape == (1, 1), algo
    with pytest.raises(ConfigError, match="given twice"):
        sweep.split_grid(["LR=1,2", "lr=3,4"])
