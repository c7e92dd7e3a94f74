"""Shared test setup: small shapes, float32, CPU; headless OpenGL (EGL) for MuJoCo frames."""
import os
import platform

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
if platform.system() == "Linux":   # read at `import mujoco`; Mesa's EGL renders without a GPU
    os.environ.setdefault("MUJOCO_GL", "egl")
