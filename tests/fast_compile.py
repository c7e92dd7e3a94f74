"""One helper for the tests' small programs, which run a few tiny steps so that compile time is
all that counts: LLVM's optimisation level 0 without its expensive passes (the same XLA graph,
the same semantics; MJX rollouts compile ~25% faster, half the time for some one-step programs)."""
import jax

FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def compile_fast(fn, *args):
    """`jax.jit(fn)` compiled for `args`' shapes with FAST_COMPILE (call it with the same kinds of args)."""
    return jax.jit(fn).lower(*args).compile(FAST_COMPILE)
