"""Shared test setup: small shapes, float32, CPU; headless OpenGL (EGL) for MuJoCo frames; one
persistent XLA compilation cache for the whole session.

The cache: many tests build their own Trainer (a fresh closure, so a fresh `jax.jit`) on the same
small shapes, and the two xdist workers and the CLI subprocesses each compile the same programs
again. With `JAX_COMPILATION_CACHE_DIR` set here (inherited by every subprocess), a program
compiled once is loaded from disk by every later test, worker and subprocess that builds it; the
cache key is the program's HLO, the compile options, the devices and the jax version, so a changed
program is compiled afresh. It lives in `.pytest_cache/jax-compile` (kept between local runs, absent on a
fresh clone); `JAX_COMPILATION_CACHE_DIR=` (empty) turns it off. `TF_CPP_MIN_LOG_LEVEL=3`
silences XLA:CPU's per-load note that the cached code was compiled for "+prefer-no-gather" (a
tuning flag, not a CPU feature), which otherwise fills every subprocess's stderr."""
import os
import pathlib
import platform

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
if platform.system() == "Linux":   # read at `import mujoco`; Mesa's EGL renders without a GPU
    os.environ.setdefault("MUJOCO_GL", "egl")

_CACHE = pathlib.Path(__file__).resolve().parent.parent / ".pytest_cache" / "jax-compile"
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE))
if os.environ["JAX_COMPILATION_CACHE_DIR"]:
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
else:
    del os.environ["JAX_COMPILATION_CACHE_DIR"]
