"""What both sides of the combat benchmark share (plain JAX, no project imports, so the SMAX
side can use it from its own venv): the random valid action sampler and the timing method."""
import time
from typing import Callable, Tuple

import jax
import jax.numpy as jnp


def random_valid_actions(key: jax.Array, avail: jax.Array) -> jax.Array:
    """`[..., A]` 0/1 -> `[...]` uniform over the available actions (inverse CDF, one uniform
    per agent: what `jax.random.choice(..., p=avail / avail.sum())` does)."""
    cdf = jnp.cumsum(avail, axis=-1)
    u = jax.random.uniform(key, avail.shape[:-1]) * cdf[..., -1]
    return jnp.sum(cdf <= u[..., None], axis=-1).astype(jnp.int32)


def time_compiled(run: Callable[[jax.Array], jax.Array], repeats: int) -> Tuple[float, float]:
    """`(compile seconds, best seconds)`: the first call of jitted `run(key)` compiles, the best
    of `repeats` later calls (fresh keys) is the timing."""
    start = time.perf_counter()
    run(jax.random.PRNGKey(0)).block_until_ready()
    compile_s = time.perf_counter() - start
    best = float("inf")
    for i in range(repeats):
        start = time.perf_counter()
        run(jax.random.PRNGKey(i + 1)).block_until_ready()
        best = min(best, time.perf_counter() - start)
    return compile_s, best
