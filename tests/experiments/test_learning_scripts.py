"""The helpers of the learning experiments: dense step rewards recovered from running returns,
per-seed finals, and the curves figure (no training here)."""
import json
import sys
from pathlib import Path
from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from experiments.imap_vs_sparse_halfcheetah import per_seed, plot, seed_finals  # noqa: E402
from experiments.reward_diagnostics import dense_step_reward  # noqa: E402


def test_dense_step_reward_from_running_episode_return():
    # one env, steps rewards 1, 2, 3 | new episode 4, 5 (done after step 2)
    ret = jnp.array([[1.0], [3.0], [6.0], [4.0], [9.0]])
    done = jnp.array([[False], [False], [True], [False], [False]])
    r, valid = dense_step_reward(SimpleNamespace(episode_return=ret, done=done))
    np.testing.assert_allclose(r[1:, 0], [2.0, 3.0, 4.0, 5.0])
    assert valid.tolist() == [[False], [True], [True], [True], [True]]


def test_seed_finals_and_curves_figure(tmp_path):
    rows = [{"env_steps": 100 * (i + 1),
             "train/episode_return_per_seed": [None, None] if i % 2 else [float(i), -float(i)]}
            for i in range(20)]
    for algo in ("a", "b"):
        (tmp_path / algo).mkdir()
        (tmp_path / algo / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    steps, rets = per_seed(tmp_path / "a")
    assert rets.shape == (20, 2) and np.isnan(rets[1]).all()
    np.testing.assert_allclose(seed_finals(rets), [18.0, -18.0])   # last 10% = 2 rows, one finite
    plot(tmp_path, ["a", "b"])
    assert (tmp_path / "curves.png").stat().st_size > 10_000


@pytest.mark.long
def test_reward_diagnostics_of_a_run_folders_checkpoints(tmp_path, capsys):
    """`reward_diagnostics.py RUN=<folder>`: one JSON line per seed at each kept checkpoint, read
    from the saved TrainStates (no training): correlations in [-1, 1], one entry per agent."""
    from experiments import run as experiments_run
    from experiments.reward_diagnostics import main
    from imap_jax import parse_overrides
    from imap_jax import run as train

    cfg = parse_overrides(["ENV=toy_continuous", "ALGO=imap", "SEEDS=2", *experiments_run.TOY])   # 4 iterations
    train(cfg, run_dir=tmp_path / "toy", progress=False)
    main([f"RUN={tmp_path / 'toy'}"])
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    assert sorted((r["iteration"], r["seed"]) for r in rows) == [(i, s) for i in (2, 4) for s in (0, 1)]
    for r in rows:
        assert -1.0 <= r["corr_R_env"] <= 1.0 and len(r["corr_A_Atot"]) == len(r["w"]) == 2
        assert all(-1.0 <= c <= 1.0 for c in r["corr_A_Atot"]) and r["adv/prop42_gap"] < 1e-4
    # POLICY_FROM: the folder's own newest actors drive every checkpoint's rollout, so the newest
    # checkpoint's rows equal the plain ones and the older checkpoint's differ from its own
    main([f"RUN={tmp_path / 'toy'}", f"POLICY_FROM={tmp_path / 'toy'}"])
    crossed = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    assert [r.pop("policy_from") for r in crossed] == ["toy"] * 4
    assert [r for r in crossed if r["iteration"] == 4] == [r for r in rows if r["iteration"] == 4]
    assert all(c["corr_R_env"] != r["corr_R_env"] for c, r in zip(crossed, rows) if r["iteration"] == 2)
