"""experiments/seed_curves.py: per-seed columns are drawn per seed, others as the seed mean,
averaged over blocks of EVERY rows; the figure's numbers are written beside it."""
import json

import numpy as np

from experiments import seed_curves


def _run(path, algo, per_seed):
    path.mkdir()
    (path / "config.json").write_text(json.dumps({"env": "terran_5_vs_5", "algo": algo, "rm_warmup": 1}))
    rows = []
    for i in range(6):
        row = {"iteration": i + 1, "env_steps": 100 * (i + 1), "ppo/entropy": 1.0 - 0.1 * i,
               "train/episode_return": None if i == 0 else float(i)}
        if per_seed:
            row["ppo/entropy_per_seed"] = [1.0 - 0.1 * i, 2.0]
        rows.append(row)
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


def test_series_averages_blocks_per_seed_or_as_the_mean(tmp_path):
    rows = seed_curves.load_rows(_run(tmp_path / "a", "imap", per_seed=True))
    steps, vals, per_seed = seed_curves.series(rows, "ppo/entropy", every=3)
    assert per_seed and steps.tolist() == [300, 600]
    np.testing.assert_allclose(vals, [[0.9, 2.0], [0.6, 2.0]])
    steps, vals, per_seed = seed_curves.series(rows, "train/episode_return", every=3)
    assert not per_seed and vals.shape == (2, 1)
    np.testing.assert_allclose(vals[:, 0], [1.5, 4.0])        # the unlogged first row is skipped
    assert seed_curves.series(rows, "rm/valid_pairs", every=3) is None


def test_plot_writes_the_figure_and_its_numbers(tmp_path):
    dirs = [_run(tmp_path / "a", "imap", True), _run(tmp_path / "b", "sparse_mappo", False)]
    out = tmp_path / "fig" / "seeds.png"
    assert seed_curves.main([str(d) for d in dirs] + [f"OUT={out}", "EVERY=2"]) == 0
    assert out.stat().st_size > 0
    data = json.loads(out.with_name("seeds.png.json").read_text())
    assert set(data) == {"terran_5_vs_5 imap RM_WARMUP=1", "terran_5_vs_5 sparse_mappo RM_WARMUP=1"}
    assert len(data["terran_5_vs_5 imap RM_WARMUP=1"]["ppo/entropy"]["values"]) == 2   # two seeds
    assert seed_curves.main([str(tmp_path / "missing"), f"OUT={out}"]) == 2
    assert seed_curves.main([str(d) for d in dirs] + [f"OUT={out}", "LOG=ppo/entropy"]) == 0
    assert seed_curves.main([str(d) for d in dirs] + [f"OUT={out}", "LOG=ppo/kl"]) == 2   # not plotted


def test_seed_groups_of_one_method_keep_their_own_numbers(tmp_path):
    a, b = _run(tmp_path / "a", "imap", True), _run(tmp_path / "b", "imap", True)
    cfg = json.loads((b / "config.json").read_text())
    (b / "config.json").write_text(json.dumps({**cfg, "seed": 3}))
    out = tmp_path / "groups.png"
    assert seed_curves.main([str(a), str(b), f"OUT={out}", "EVERY=2"]) == 0
    data = json.loads(out.with_name("groups.png.json").read_text())
    assert set(data) == {"terran_5_vs_5 imap RM_WARMUP=1 SEED=0", "terran_5_vs_5 imap RM_WARMUP=1 SEED=3"}
    # the same seed group from two OUTs: both kept, the second under its run dir
    c = _run(tmp_path / "c", "imap", True)
    with open(c / "metrics.jsonl", "a") as f:       # a running run: its last line half written
        f.write('{"iteration": 7, "env_')
    assert seed_curves.main([str(a), str(b), str(c), f"OUT={out}", "EVERY=2"]) == 0
    data = json.loads(out.with_name("groups.png.json").read_text())
    assert set(data) == {"terran_5_vs_5 imap RM_WARMUP=1 SEED=0", "terran_5_vs_5 imap RM_WARMUP=1 SEED=3",
                         f"terran_5_vs_5 imap RM_WARMUP=1 SEED=0 ({c})"}
    assert data[f"terran_5_vs_5 imap RM_WARMUP=1 SEED=0 ({c})"]["ppo/entropy"]["env_steps"] == [200, 400, 600]
