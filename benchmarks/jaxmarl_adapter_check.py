"""JaxMARL's own training functions on our envs through `envs.adapters.jaxmarl`.

    make bench-jaxmarl JAXMARL_BASELINES=/path/to/JaxMARL/baselines
    .venv-bench/bin/python benchmarks/jaxmarl_adapter_check.py BASELINES=DIR UPDATES=3

Runs in the benchmark venv (`.venv-bench`, requirements/bench.txt: jaxmarl 0.2.0), never in the
project's. Three checks, each printed as one row:
  api     jaxmarl's own `LogWrapper` / `SMAXLogWrapper` over the adapter, reset and step under
          jit(vmap) with random valid actions (`get_avail_actions`), on both tasks.
  mappo   `make_train` of JaxMARL's `baselines/MAPPO/mappo_rnn_smax.py` (MAPPO, GRU actor and
          centralised GRU critic on `obs['world_state']`, action masks) on protoss_5_vs_5.
  ippo    `make_train` of `baselines/IPPO/ippo_ff_mabrax.py` (IPPO, feed-forward Gaussian
          policy) on halfcheetah_2x3, or on each task of IPPO_TASKS (e.g. the MABrax names
          ant_4x2, walker2d_2x3, humanoid_9_8).
The baseline scripts are loaded unmodified from BASELINES (a JaxMARL checkout's `baselines/`
folder; they are not part of this project or of the jaxmarl wheel) with their YAML configs; only
two module-level names are pointed at our env (`HeuristicEnemySMAX`/`map_name_to_scenario` in the
MAPPO script, `jaxmarl.make` in the IPPO script), and `wandb`, `hydra`, `omegaconf` are replaced by
stubs (they are used only for logging and the command-line entry point; the `wandb.log` stub
records the metrics printed below). Options (KEY=value): BASELINES, CHECKS (api,mappo,ippo),
UPDATES (3), MAPPO_ENVS (16), MAPPO_STEPS (64), IPPO_TASKS (halfcheetah_2x3), IPPO_ENVS (16),
IPPO_STEPS (100), IPPO_EPISODE (100: the episode length, so that episodes end within a few
updates; 1000 is the tasks' default), SEED (0).
Timing as benchmarks in the jaxmarl_train_speed method: trace+compile (AOT) apart from the run.
"""
from __future__ import annotations

import contextlib
import importlib.util
import io
import math
import os
import platform
import re
import sys
import time
import types

import jax
import jax.numpy as jnp
import numpy as np
import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import envs.adapters  # noqa: E402

SCRIPTS = {
    "mappo": ("MAPPO/mappo_rnn_smax.py", "MAPPO/config/mappo_homogenous_rnn_smax.yaml"),
    "ippo": ("IPPO/ippo_ff_mabrax.py", "IPPO/config/ippo_ff_mabrax.yaml"),
}
TASKS = {"mappo": "protoss_5_vs_5", "ippo": "halfcheetah_2x3"}
LOG = []  # what the baselines' `wandb.log` calls received, in order


# ------------------------------------------------------------------ stubs and loading
def install_stubs():
    """Stand-ins for wandb (records `log`), hydra (`main` decorator) and omegaconf."""
    wandb = types.ModuleType("wandb")
    wandb.init = lambda *args, **kwargs: None
    wandb.log = lambda metric, step=None, **kwargs: LOG.append(
        {k: np.asarray(v) for k, v in metric.items()})
    hydra = types.ModuleType("hydra")
    hydra.main = lambda *args, **kwargs: (lambda fn: fn)
    omegaconf = types.ModuleType("omegaconf")
    omegaconf.OmegaConf = types.SimpleNamespace(to_container=lambda c, **kw: c,
                                                load=load_config)
    sys.modules.update(wandb=wandb, hydra=hydra, omegaconf=omegaconf)


NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")


def load_config(path):
    """A baseline's YAML config; numbers like `1e-3` (strings to PyYAML) become floats."""
    with open(path) as f:
        cfg = yaml.safe_load(f)
    return {k: float(v) if isinstance(v, str) and NUMBER.match(v) else v for k, v in cfg.items()}


def load_baseline(baselines: str, which: str):
    """(module, config) of a baseline script, executed from its own file."""
    script, config = (os.path.join(baselines, p) for p in SCRIPTS[which])
    for path in (script, config):
        if not os.path.exists(path):
            raise SystemExit(f"{path} not found: BASELINES must be a JaxMARL checkout's "
                             f"baselines/ folder")
    spec = importlib.util.spec_from_file_location(f"jaxmarl_baseline_{which}", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module, load_config(config)


# ------------------------------------------------------------------ checks
def check_api(name: str, num_envs: int = 8, steps: int = 20, seed: int = 0):
    """jaxmarl's log wrapper over the adapter: (steps run, episodes finished)."""
    from jaxmarl.wrappers.baselines import LogWrapper, SMAXLogWrapper

    base = envs.adapters.jaxmarl(name, episode_length=10)
    env = SMAXLogWrapper(base) if base.env.discrete else LogWrapper(base)

    def act(key, state):
        keys = jax.random.split(key, base.num_agents)
        if base.env.discrete:
            avail = base.get_avail_actions(state.env_state)
            return {a: jax.random.categorical(k, jnp.log(avail[a].astype(jnp.float32)))
                    for k, a in zip(keys, base.agents)}
        return {a: base.action_space(a).sample(k) for k, a in zip(keys, base.agents)}

    def run(key):
        key, sub = jax.random.split(key)
        obs, state = jax.vmap(env.reset)(jax.random.split(sub, num_envs))

        def body(carry, key):
            state, _ = carry
            k_act, k_step = jax.random.split(key)
            actions = jax.vmap(act)(jax.random.split(k_act, num_envs), state)
            obs, state, reward, done, info = jax.vmap(env.step)(
                jax.random.split(k_step, num_envs), state, actions)
            return (state, obs), (done["__all__"], reward[base.agents[0]],
                                  info["returned_episode"])

        (_, obs), (done, reward, returned) = jax.lax.scan(body, (state, obs),
                                                          jax.random.split(key, steps))
        return obs, done, reward, returned

    obs, done, reward, returned = jax.jit(run)(jax.random.PRNGKey(seed))
    assert set(obs) == set(base.agents) | {"world_state"}, sorted(obs)
    assert obs[base.agents[0]].shape == (num_envs, base.env.obs_size)
    assert obs["world_state"].shape == (num_envs, base.state_size)
    assert bool(jnp.all(jnp.isfinite(reward))), "non-finite reward"
    assert bool(jnp.all(returned[..., 0] == done)), "LogWrapper's returned_episode != done"
    return steps * num_envs, int(done.sum())


def run_baseline(which: str, opts, name: str):
    """Compile and run a baseline's `make_train` on our task `name`: a result dict."""
    module, cfg = load_baseline(opts["BASELINES"], which)
    if which == "mappo":
        module.map_name_to_scenario = lambda map_name: map_name
        module.HeuristicEnemySMAX = lambda scenario, **smax_kwargs: envs.adapters.jaxmarl(scenario)
        cfg.update(MAP_NAME=name, NUM_ENVS=opts["MAPPO_ENVS"], NUM_STEPS=opts["MAPPO_STEPS"])
    else:
        module.jaxmarl = types.SimpleNamespace(make=envs.adapters.jaxmarl)
        cfg.update(ENV_NAME=name, NUM_ENVS=opts["IPPO_ENVS"], NUM_STEPS=opts["IPPO_STEPS"],
                   ENV_KWARGS={"episode_length": opts["IPPO_EPISODE"]})
    cfg["TOTAL_TIMESTEPS"] = opts["UPDATES"] * cfg["NUM_STEPS"] * cfg["NUM_ENVS"]
    cfg["SEED"] = opts["SEED"]
    rng = jax.random.PRNGKey(cfg["SEED"])
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):  # the scripts print debug lines when tracing
        if which == "mappo":
            train = module.make_train(cfg)
        else:
            rng, rng_init = jax.random.split(rng)
            train = module.make_train(cfg, rng_init)
        compiled = jax.jit(train).lower(rng).compile()
    t1 = time.perf_counter()
    del LOG[:]
    jax.block_until_ready(compiled(rng))
    t2 = time.perf_counter()
    steps = cfg["NUM_UPDATES"] * cfg["NUM_STEPS"] * cfg["NUM_ENVS"]
    if len(LOG) != cfg["NUM_UPDATES"]:
        raise AssertionError(f"{which}: {len(LOG)} logged updates, expected {cfg['NUM_UPDATES']}")
    losses = [float(m["total_loss"]) for m in LOG]
    if not all(math.isfinite(x) for x in losses):
        raise AssertionError(f"{which}: non-finite loss {losses}")
    if which == "mappo":
        ret = [float(m["returns"]) for m in LOG]
        win = [float(m["win_rate"]) for m in LOG]
        extra = f"returns {fmt(ret)}; win rate {fmt(win)}"
    else:
        ret = [float(m["returned_episode_returns"]) for m in LOG]
        extra = f"returned_episode_returns (mean over steps) {fmt(ret)}"
    return dict(name=name, size=f"{cfg['NUM_ENVS']}x{cfg['NUM_STEPS']}x{cfg['NUM_UPDATES']}",
                compile_s=t1 - t0, run_s=t2 - t1, speed=steps / (t2 - t1),
                detail=f"loss {fmt(losses)}; {extra}")


def fmt(xs):
    return "[" + ", ".join("nan" if math.isnan(x) else f"{x:.3g}" for x in xs) + "]"


def parse_args(argv):
    opts = {"BASELINES": os.environ.get("JAXMARL_BASELINES", ""), "CHECKS": "api,mappo,ippo",
            "UPDATES": 3, "MAPPO_ENVS": 16, "MAPPO_STEPS": 64, "IPPO_TASKS": TASKS["ippo"],
            "IPPO_ENVS": 16, "IPPO_STEPS": 100, "IPPO_EPISODE": 100, "SEED": 0}
    text = ("BASELINES", "CHECKS", "IPPO_TASKS")
    for arg in argv:
        key, _, value = arg.partition("=")
        if key not in opts:
            raise SystemExit(f"unknown option {key!r}; valid: {', '.join(opts)}")
        opts[key] = value if key in text else int(value)
    unknown = set(opts["CHECKS"].split(",")) - {"api", "mappo", "ippo"}
    if unknown:
        raise SystemExit(f"CHECKS: unknown {', '.join(sorted(unknown))}; choose from api, mappo, ippo")
    return opts


def main(argv):
    opts = parse_args(argv)
    import jaxmarl

    print(f"machine: {platform.machine()} {os.cpu_count()} cores, {platform.system()}, "
          f"jax {jax.__version__} ({jax.default_backend()}), jaxmarl {jaxmarl.__version__}")
    print(f"{'check':<8}{'task':<18}{'envs x steps x updates':>24}{'compile s':>11}{'run s':>8}"
          f"{'env steps/s':>13}  result")
    checks = opts["CHECKS"].split(",")
    if "api" in checks:
        for name in TASKS.values():
            steps, episodes = check_api(name)
            print(f"{'api':<8}{name:<18}{'8x20x1':>24}{'-':>11}{'-':>8}{'-':>13}  ok: "
                  f"{steps} env steps, {episodes} episodes ended, LogWrapper agrees", flush=True)
    trains = [(w, n) for w in ("mappo", "ippo") if w in checks
              for n in (opts["IPPO_TASKS"].split(",") if w == "ippo" else [TASKS[w]])]
    if trains and not opts["BASELINES"]:
        print("mappo/ippo: SKIPPED (set BASELINES=<JaxMARL checkout>/baselines or "
              "JAXMARL_BASELINES)")
        return
    if trains:
        install_stubs()
    for which, name in trains:
        r = run_baseline(which, opts, name)
        print(f"{which:<8}{r['name']:<18}{r['size']:>24}{r['compile_s']:>11.1f}{r['run_s']:>8.1f}"
              f"{r['speed']:>13,.0f}  ok: {r['detail']}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
