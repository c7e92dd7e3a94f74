"""What the benchmarks share (plain JAX, no project imports, so the SMAX side can use it from its
own venv): the timing method and the random valid action sampler."""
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


def best_time(fn: Callable[[], object], repeats: int) -> Tuple[float, float]:
    """`(first-call seconds, best of `repeats` later calls)` of `fn()`; the first call of a
    jitted function includes its compilation. Results are blocked on before the clock stops."""
    start = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - start
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - start)
    return first, best


def mean_time(fn: Callable[..., object], *args, repeats: int = 1) -> Tuple[float, object]:
    """`(mean seconds of `repeats` calls, last output)` of `fn(*args)` after one compile +
    warm-up call; for calls whose run-to-run spread is part of the figure (a whole iteration)."""
    out = fn(*args)
    jax.block_until_ready(out)
    start = time.perf_counter()
    for _ in range(repeats):
        out = fn(*args)
        jax.block_until_ready(out)
    return (time.perf_counter() - start) / repeats, out


def time_compiled(run: Callable[[jax.Array], jax.Array], repeats: int) -> Tuple[float, float]:
    """`best_time` of jitted `run(key)` with a fresh key per call: `(compile s, best s)`."""
    keys = iter([jax.random.PRNGKey(i) for i in range(repeats + 1)])
    return best_time(lambda: run(next(keys)), repeats)
