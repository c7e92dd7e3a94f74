"""imap-jax: IMAP for sparse-reward cooperative MARL in JAX.

    policy = imap_jax.load_policy("runs/<dir>")    # a trained actor as a jit-able function
"""


def __getattr__(name):
    if name == "load_policy":   # imported on first use: `import imap_jax.config` stays light
        from imap_jax.policy import load_policy

        return load_policy
    raise AttributeError(f"module 'imap_jax' has no attribute {name!r}")


__all__ = ["load_policy"]
