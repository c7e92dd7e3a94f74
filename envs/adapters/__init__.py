"""Our tasks in other people's stacks: PettingZoo's `ParallelEnv` and JaxMARL's `MultiAgentEnv`.

    import envs.adapters
    par_env = envs.adapters.pettingzoo("protoss_5_vs_5")      # numpy in/out, EPyMARL/BenchMARL
    jax_env = envs.adapters.jaxmarl("halfcheetah_2x3")         # pure JAX, JaxMARL's baselines

Both wrap one task of `envs.make(name, **overrides)` and use only the env contract of
`envs/core.py` (reset/step and `EnvState` fields), so they work with any physics backend.
Neither imports its peer library at module level: the PettingZoo adapter needs `pettingzoo` and
`gymnasium` (the `adapters` extra of pyproject.toml), the JaxMARL adapter needs nothing beyond
JAX (it is duck-typed). See docs/adapters.md.
"""
from __future__ import annotations

from typing import Any, Dict, Optional

__all__ = ["pettingzoo", "jaxmarl"]


def pettingzoo(name: str, *, action_mask: str = "info", render_mode: Optional[str] = None,
               compiler_options: Optional[Dict[str, Any]] = None, **overrides):
    """A PettingZoo `ParallelEnv` over task `name` (see `envs.adapters.pettingzoo_env`).

    Args:
      name: a task of `envs.names()` (or an alias).
      action_mask: where discrete tasks put each agent's `action_mask`: 'info' (default) or
        'observation' (a Dict observation {'observation', 'action_mask'}).
      render_mode: must be None (no renderer).
      compiler_options: XLA options for the jitted reset/step, e.g.
        {'xla_backend_optimization_level': 0} to compile faster.
      **overrides: keyword overrides of the task's defaults, passed to `envs.make`.
    """
    from envs.adapters import pettingzoo_env  # needs pettingzoo and gymnasium
    return pettingzoo_env.make(name, action_mask=action_mask, render_mode=render_mode,
                               compiler_options=compiler_options, **overrides)


def jaxmarl(name: str, **overrides):
    """A JaxMARL-style `MultiAgentEnv` over task `name` (see `envs.adapters.jaxmarl_env`)."""
    from envs.adapters import jaxmarl_env
    return jaxmarl_env.make(name, **overrides)
