"""imap-jax: IMAP for sparse-reward cooperative MARL in JAX.

The public API: what experiments/ and benchmarks/ use (tests/imap_jax/test_import_graph.py
checks it), each name imported on first use so that `import imap_jax.keys` stays light.

    cfg = imap_jax.parse_overrides(["ENV=halfcheetah", "SEEDS=5"])  # Config, or ConfigError
    summary = imap_jax.run(cfg, run_dir)                           # the host loop: chunks,
                                                                   # checkpoints, metrics.jsonl
    train = imap_jax.make_train(cfg)                               # the compiled core, pure:
    state, metrics = jax.jit(jax.vmap(train))(keys)                # (Trainer: its pieces)
    policy = imap_jax.load_policy("runs/<dir>")                    # a trained actor, jit-able
    cfg, env, state, iteration = imap_jax.load_checkpoint("runs/<dir>")

The compiled core (config, the stages, `train`) never touches files or clocks; the host side
(`host`, `checkpoint`, `evaluate`, `policy`, `sweep`, `cli`) drives it; the import-graph test
keeps the core from importing the host side.
"""

# name -> the module that defines it (each imported statically below, on first use)
API = {
    # the configuration
    "Config": "config", "ConfigError": "keys", "parse_overrides": "config", "key_value": "keys",
    "split_keys": "keys", "missing_extra": "keys", "VARIANTS": "algorithms", "get_variant": "algorithms",
    # the compiled core
    "Trainer": "train", "TrainState": "train", "make_train": "train", "RETURN_KEY": "train",
    # the host side: training, run folders, evaluation, trained policies
    "run": "host", "Runner": "host", "CONFIG_FILE": "checkpoint", "METRICS_FILE": "checkpoint",
    "CKPT_DIR": "checkpoint", "Checkpointer": "checkpoint", "config_of": "checkpoint", "read_jsonl": "checkpoint",
    "load_checkpoint": "evaluate", "make_evaluator": "evaluate", "WON_KEY": "evaluate", "EVAL_FILE": "evaluate",
    "load_policy": "policy",
}
__all__ = sorted(API)


def __getattr__(name):
    module = API.get(name)
    if module == "config":
        from imap_jax import config as source
    elif module == "keys":
        from imap_jax import keys as source
    elif module == "algorithms":
        from imap_jax import algorithms as source
    elif module == "train":
        from imap_jax import train as source
    elif module == "host":
        from imap_jax import host as source
    elif module == "checkpoint":
        from imap_jax import checkpoint as source
    elif module == "evaluate":
        from imap_jax import evaluate as source
    elif module == "policy":
        from imap_jax import policy as source
    else:
        raise AttributeError(f"module 'imap_jax' has no attribute {name!r}")
    return getattr(source, name)
