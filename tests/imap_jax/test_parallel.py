"""Seeds sharded over devices give the same numbers as plain vmap (2 CPU devices, subprocess)."""
import os
import subprocess
import sys
import textwrap

import pytest

from imap_jax import parallel

SCRIPT = textwrap.dedent(
    """
    import jax, jax.numpy as jnp, numpy as np
    from imap_jax.parallel import run_seeds, seed_mesh
    assert len(jax.devices()) == 2, jax.devices()

    def train(key):
        # a few SGD steps on a per-seed random least-squares problem
        ka, kb = jax.random.split(key)
        a = jax.random.normal(ka, (8, 3)); b = jax.random.normal(kb, (8,))
        def step(w, _):
            g = jax.grad(lambda w: jnp.mean((a @ w - b) ** 2))(w)
            return w - 0.1 * g, jnp.mean((a @ w - b) ** 2)
        w, losses = jax.lax.scan(step, jnp.zeros(3), None, length=20)
        return {"w": w, "loss": losses}

    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    out = run_seeds(train, keys)
    ref = jax.jit(jax.vmap(train))(keys)
    np.testing.assert_allclose(out["w"], ref["w"], rtol=1e-6, atol=1e-6)
    assert len(out["w"].sharding.device_set) == 2
    shards = out["w"].addressable_shards
    assert sorted(s.data.shape[0] for s in shards) == [2, 2]
    try:
        run_seeds(train, keys[:3])
    except ValueError as e:
        assert "multiple of 2" in str(e)
    else:
        raise AssertionError("3 seeds on 2 devices should fail")
    print("OK")
    """
)


def test_sharded_seeds_match_vmap_on_two_cpu_devices():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True,
                          timeout=180)
    assert proc.returncode == 0 and "OK" in proc.stdout, proc.stderr[-3000:]


def test_check_divisible_message():
    parallel.check_divisible(5, 1)  # one device takes any count
    parallel.check_divisible(6, 3)
    with pytest.raises(ValueError, match="SEEDS=4"):
        parallel.check_divisible(3, 2)
