"""The host loop shards the seed axis over every local device: on 2 forced CPU devices (a
subprocess, since XLA reads the flag at start-up) the carried state lives on both devices, and
the trained seeds equal those of the same run on one device."""
import json
import os
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    from imap_jax import host, parallel
    from imap_jax.config import parse_overrides
    assert jax.device_count() == 2
    cfg = parse_overrides(["ENV=toy_discrete", "ALGO=sparse_mappo", "SEEDS=2", "TOTAL_STEPS=128",
                           "NUM_ENVS=4", "ROLLOUT_LEN=16", "MINIBATCH_SIZE=32", "EPOCHS=2", "HIDDEN=16",
                           "ENV_EPISODE_LENGTH=8", "CHUNK_ITERS=2"])
    seen, finals = [], []
    def on_chunk(state, it):
        leaf = jax.tree_util.tree_leaves(state.params.actor)[0]
        seen.append(len(leaf.sharding.device_set))
        finals.append(jax.device_get(state.params.actor))
    both = host.run(cfg, sys.argv[1] + "/two", progress=False, on_chunk=on_chunk)
    one = host.run(cfg, sys.argv[1] + "/one", progress=False, on_chunk=on_chunk,
                   mesh=parallel.seed_mesh(jax.devices()[:1]))
    diff = max(float(np.max(np.abs(a - b))) for a, b in
               zip(jax.tree_util.tree_leaves(finals[0]), jax.tree_util.tree_leaves(finals[1])))
    print(json.dumps({"devices": [both["devices"], one["devices"]], "seen": seen, "diff": diff}))
""")


@pytest.mark.long
def test_seeds_shard_over_two_cpu_devices_and_match_one_device(tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path)], env=env, capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["devices"] == [2, 1]
    assert result["seen"] == [2, 1]
    assert result["diff"] < 1e-5
