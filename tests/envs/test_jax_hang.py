"""Regression guard for the jax 0.10 hang of vmapped `mjx.step` on CPU (REFERENCE.md section 1).

With jax/jaxlib 0.10.x, `jax.jit(jax.vmap(mjx.step))` over >= ~824 HalfCheetah envs hangs after a
few calls (batched LAPACK Cholesky on the CPU thread pool). The check runs in a subprocess with
a timeout so that an upgrade that brings the hang back fails loudly instead of hanging CI. A guard
of the pinned stack, not of the code (~1.5 min on 2 cores): in `make test-long`, which .ci/run
runs after make test.
"""
import os
import subprocess
import sys
import textwrap

import pytest

NUM_ENVS = 1024
CALLS = 40
TIMEOUT_S = 240

SCRIPT = textwrap.dedent(
    f"""
    import jax, jax.numpy as jnp, numpy as np
    from mujoco import mjx
    from envs.mamujoco import tasks
    from envs.mamujoco.env import load_model

    model = load_model(tasks.HALFCHEETAH, "fastest")   # Newton solver: Cholesky every step
    mx = mjx.put_model(model)
    d0 = mjx.make_data(mx).replace(time=jnp.zeros((), jnp.float32))
    step = jax.jit(jax.vmap(lambda d, u: mjx.step(mx, d.replace(ctrl=u))))
    d = jax.vmap(lambda _: d0)(jnp.arange({NUM_ENVS}))
    rng = np.random.default_rng(0)
    for _ in range({CALLS}):
        u = jnp.asarray(rng.uniform(-1, 1, ({NUM_ENVS}, model.nu)), jnp.float32)
        d = step(d, u)
    jax.block_until_ready(d)
    assert bool(jnp.isfinite(d.qpos).all())
    print("OK", d.qpos.shape)
    """
)


@pytest.mark.long
def test_vmapped_mjx_step_over_1024_envs_does_not_hang():
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    try:
        proc = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True,
                              timeout=TIMEOUT_S, env=env, cwd=root)
    except subprocess.TimeoutExpired as err:
        raise AssertionError(
            f"{CALLS} calls of vmapped mjx.step over {NUM_ENVS} envs did not finish in "
            f"{TIMEOUT_S} s: the jax 0.10 CPU hang is back (pin jax/jaxlib 0.9.2)") from err
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"OK ({NUM_ENVS}, 9)" in proc.stdout
