"""bf16 vs f32 matmul throughput of XLA on this CPU, at the PPO update's shapes.

    .venv/bin/python benchmarks/bf16_matmul.py
    XLA_FLAGS=--xla_cpu_use_onednn=true .venv/bin/python benchmarks/bf16_matmul.py

A dependent chain of [rows x 256] @ [256 x 256] matmuls (rows 512 = the MaMuJoCo minibatch,
4096 = a large batch), in each dtype; prints GFLOP/s. bf16 is worth an option for the PPO
update only if it beats f32 here (docs/trainer.md, "bf16").
"""
import time, jax, jax.numpy as jnp
def bench(dtype, rows=512, width=256, chain=64, prec=None):
    a = (jnp.ones((rows, width)) * 0.01).astype(dtype); w = jnp.eye(width, dtype=dtype)
    f = jax.jit(lambda a, w: jax.lax.fori_loop(0, chain, lambda i, x: jnp.dot(x, w, preferred_element_type=dtype), a))
    f(a, w).block_until_ready(); best = 1e9
    for _ in range(5):
        t = time.perf_counter(); f(a, w).block_until_ready(); best = min(best, time.perf_counter() - t)
    return chain * 2 * rows * width * width / best / 1e9
print(f"jax {jax.__version__} on {jax.default_backend()}; GFLOP/s of [rows x 256] @ [256 x 256]")
for rows in (512, 4096):
    print("rows", rows, "f32", round(bench(jnp.float32, rows)), "bf16", round(bench(jnp.bfloat16, rows)))
