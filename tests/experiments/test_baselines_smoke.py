"""The smoke script's host-side pieces (no training): run list, overrides, curve filling,
ordering with tie-break, merging sharded results into one file the report reads."""
import json

import numpy as np

from experiments import baselines_smoke as smoke
from experiments.report import load
from imap_jax import algorithms


def test_run_names_cover_every_variant_and_the_paper_delta():
    names = smoke.run_names()
    assert set(algorithms.VARIANTS) <= set(names) and "imap_paper_delta" in names
    args = smoke.overrides_for("imap_paper_delta", "halfcheetah_2x3", 1600, 2, "continuous", ["LR=1e-3"])
    assert "ALGO=imap" in args and "LOCAL_DELTA=paper" in args and args[-1] == "LR=1e-3"


def test_forward_fill():
    filled = smoke.forward_fill(np.array([np.nan, 2.0, np.nan, np.nan, 5.0, np.nan]))
    np.testing.assert_array_equal(filled, [2.0, 2.0, 2.0, 2.0, 5.0, 5.0])
    np.testing.assert_array_equal(smoke.forward_fill(np.array([np.nan, np.nan])), [0.0, 0.0])


def _run(env, algo, seed, final, ret):
    return {"env": env, "algo": algo, "seed": seed, "final": final, "eval_return": ret,
            "steps": [1, 2], "curve": [0.0, final]}


def test_ordering_breaks_ties_by_eval_return_and_merge_reads_back(tmp_path):
    a = {"experiment": "baselines_smoke", "machine": "m", "command": "one", "budget": {"x": 1},
         "runs": [_run("hc", "imap", 0, 3.0, 3.0), _run("hc", "imap", 1, 5.0, 5.0),
                  _run("hc", "sl_mappo", 0, 1.0, 1.0)]}
    b = dict(a, command="two", runs=[_run("combat", "imap", 0, 0.0, 2.0), _run("combat", "sl_mappo", 0, 0.0, 6.0)])
    paths = []
    for i, part in enumerate((a, b)):
        paths.append(tmp_path / f"{i}.json")
        paths[-1].write_text(json.dumps(part))
    merged = smoke.merge([str(p) for p in paths])
    assert merged["command"] == "one ; two" and merged["budget"] == {"x": 1} and len(merged["runs"]) == 5
    order = smoke.ordering(merged["runs"])
    assert [r[0] for r in order["hc"]] == ["imap", "sl_mappo"] and order["hc"][0][1:3] == (4.0, 1.0)
    assert [r[0] for r in order["combat"]] == ["sl_mappo", "imap"]
    out = tmp_path / "merged"
    assert smoke.main(["--merge", *map(str, paths), "--out", str(out)]) == 0
    assert len(load(out / "results.json")["runs"]) == 5
