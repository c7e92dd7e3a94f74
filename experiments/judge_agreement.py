"""How often two preference judges agree on the same episode pairs.

    python -m experiments.judge_agreement --env protoss_5_vs_5 --judges rule,features
    LLM_URL=http://127.0.0.1:8000 LLM_MODEL=Qwen/Qwen3-4B \\
        python -m experiments.judge_agreement --env protoss_5_vs_5 --judges features,llm --pairs 256
    python -m experiments.judge_agreement --judges features,llm --serve-smollm2 --pairs 8

Episodes come from the combat env (`--source env`) under a policy that mixes the built-in AI
with random valid actions, each env at its own noise level from 0 (the AI) to 1 (random), so
that wins, losses and everything between show up, each with the env's sparse episode return;
or from random plausible feature vectors (`--source synthetic`, no env compile), whose return
is the features' won - lost. Pairs are drawn uniformly among distinct episodes.

Each judge is built as training builds it, by `imap_jax.judges.registry` from a Config of the
scenario with `TIES=half` (every pair gets a label; equal returns read as a tie) and the
`--llm-*` options as its `LLM_*` keys; so `llm` keeps the rule label for a `#0` answer, as
`JUDGE=llm` does.

A label is decisive when `|p - 0.5| > margin`: it says "a" or "b", otherwise "tie". The report
gives, per judge, how often it is decisive, and per pair of judges the 3x3 table of
(a, tie, b) outcomes, the agreement among pairs both call decisively, the agreement over all
pairs (ties included), and the correlation of p. For the LLM, its stats (latency, cache hit
rate, fallbacks) are printed too.
"""
from __future__ import annotations

import argparse
import itertools
import sys
import time
from types import SimpleNamespace
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from envs.combat import features as combat_features
from imap_jax.config import Config
from imap_jax.judges import registry
from imap_jax.judges.base import Judge
from imap_jax.judges.llm import LLM_CACHE_OFF

OUTCOMES = ("a", "tie", "b")
DEFAULT_MARGIN = 0.05


# -- episodes --------------------------------------------------------------------------------------

def scenario_namespace(name: str, episode_length: int):
    """Attributes the judges read from a combat env, from the scenario name alone."""
    race, n, _, m = name.split("_")
    return SimpleNamespace(name=name, race=race, num_allies=int(n), num_enemies=int(m),
                           unit_type_names=combat_features.RACE_UNITS[race],
                           episode_length=episode_length)


def synthetic_features(rng: np.random.Generator, n_allies: int, n_enemies: int,
                       count: int, max_steps: int, shields: bool) -> np.ndarray:
    """`[count, F]` random but consistent terminal features: dead units have 0 health,
    deaths match, `won` means every enemy died while an ally lives, `lost` the reverse (both
    dead: a draw), enemies mirror the allies' unit types."""
    n_types = 3
    out = []
    for _ in range(count):
        ally_t = rng.integers(0, n_types, n_allies)
        enemy_t = np.resize(ally_t, n_enemies)
        ally_alive = rng.random(n_allies) < rng.random()
        enemy_alive = rng.random(n_enemies) < rng.random()
        ally_h = np.where(ally_alive, rng.uniform(0.05, 1.0, n_allies), 0.0)
        enemy_h = np.where(enemy_alive, rng.uniform(0.05, 1.0, n_enemies), 0.0)
        ally_s = ally_h * rng.random(n_allies) if shields else np.zeros(n_allies)
        enemy_s = enemy_h * rng.random(n_enemies) if shields else np.zeros(n_enemies)
        won = float(ally_alive.any() and not enemy_alive.any())
        lost = float(enemy_alive.any() and not ally_alive.any())
        out.append(np.concatenate([
            ally_t, ally_h, ally_s, enemy_t, enemy_h, enemy_s,
            [n_allies - ally_alive.sum(), n_enemies - enemy_alive.sum(),
             rng.integers(10, max_steps + 1), lost, won]]))
    return np.asarray(out, np.float32)


def env_episodes(env, num_envs: int, num_steps: int, seed: int) -> Tuple[np.ndarray, np.ndarray]:
    """`([episodes, F], [episodes])`: features and summed env rewards (the sparse return, with
    `env`'s reward) of every episode finished in `num_steps` steps of `num_envs` combat envs;
    env e takes a random valid action with probability e / (num_envs - 1), the built-in AI's
    action otherwise."""
    import jax
    import jax.numpy as jnp

    noise = jnp.linspace(0.0, 1.0, num_envs)

    def act(state, key, eps):
        key_mix, key_rand = jax.random.split(key)
        logits = jnp.where(state.avail_actions, 0.0, -jnp.inf)
        random = jax.random.categorical(key_rand, logits)
        scripted = env.heuristic_actions(state)
        use_random = jax.random.uniform(key_mix, random.shape) < eps
        return jnp.where(use_random, random, scripted).astype(jnp.int32)

    def rollout(key):
        key_reset, key_steps = jax.random.split(key)
        states = jax.vmap(env.reset)(jax.random.split(key_reset, num_envs))

        def body(carry, key):
            states, ret = carry
            keys = jax.random.split(key, num_envs)
            actions = jax.vmap(act)(states, keys, noise)
            states = jax.vmap(env.step)(states, actions)
            ret = ret + states.reward
            return (states, jnp.where(states.done, 0.0, ret)), (states.features, states.done, ret)

        carry = (states, jnp.zeros((num_envs,)))
        _, (feats, done, ret) = jax.lax.scan(body, carry, jax.random.split(key_steps, num_steps))
        return feats, done, ret

    feats, done, ret = jax.device_get(jax.jit(rollout)(jax.random.PRNGKey(seed)))
    done = np.asarray(done)
    return np.asarray(feats)[done], np.asarray(ret, np.float32)[done]


def sample_pairs(num_episodes: int, num_pairs: int, rng: np.random.Generator
                 ) -> Tuple[np.ndarray, np.ndarray]:
    """`[P]`, `[P]` indices of distinct episodes, uniformly."""
    if num_episodes < 2:
        raise ValueError(f"need at least 2 episodes, got {num_episodes}")
    a = rng.integers(0, num_episodes, num_pairs)
    b = (a + rng.integers(1, num_episodes, num_pairs)) % num_episodes
    return a, b


def sparse_returns(features: np.ndarray) -> np.ndarray:
    """`[...]` the sparse return the features imply: +1 won, -1 lost, 0 otherwise (SMACv2's,
    time-outs 0); for synthetic episodes, which have no env."""
    return np.asarray(combat_features.sparse_return(features), np.float32)


# -- agreement -------------------------------------------------------------------------------------

def outcomes(p: np.ndarray, margin: float = DEFAULT_MARGIN) -> np.ndarray:
    """`[P]` int: 0 "a", 1 "tie", 2 "b" (index into OUTCOMES)."""
    p = np.asarray(p, np.float64)
    return np.where(p > 0.5 + margin, 0, np.where(p < 0.5 - margin, 2, 1))


def agreement(p1: np.ndarray, p2: np.ndarray, margin: float = DEFAULT_MARGIN) -> Dict[str, object]:
    """Agreement of two judges' labels `[P]` on the same pairs.

    Returns: `table` `[3, 3]` counts (rows judge 1, columns judge 2, in OUTCOMES order),
    `both_decisive` count, `decisive_agreement` (fraction of those where both pick the same
    episode; nan when none), `agreement` (same outcome, ties included), `correlation` of p
    (nan when either is constant).
    """
    o1, o2 = outcomes(p1, margin), outcomes(p2, margin)
    table = np.zeros((3, 3), int)
    np.add.at(table, (o1, o2), 1)
    both = (o1 != 1) & (o2 != 1)
    p1, p2 = np.asarray(p1, np.float64), np.asarray(p2, np.float64)
    constant = p1.std() == 0 or p2.std() == 0
    return {
        "table": table,
        "both_decisive": int(both.sum()),
        "decisive_agreement": float((o1[both] == o2[both]).mean()) if both.any() else float("nan"),
        "agreement": float((o1 == o2).mean()) if len(o1) else float("nan"),
        "correlation": float("nan") if constant else float(np.corrcoef(p1, p2)[0, 1]),
    }


def format_report(names: Sequence[str], labels: Dict[str, np.ndarray],
                  margin: float = DEFAULT_MARGIN) -> str:
    """Text report: per judge decisiveness, per pair of judges the agreement and the table."""
    lines = []
    n_pairs = len(next(iter(labels.values())))
    lines.append(f"{n_pairs} pairs; a label is decisive when |p - 0.5| > {margin}")
    for name in names:
        o = outcomes(labels[name], margin)
        counts = ", ".join(f"{k} {np.mean(o == i):.1%}" for i, k in enumerate(OUTCOMES))
        lines.append(f"  {name:>9}: {counts}")
    for first, second in itertools.combinations(names, 2):
        ag = agreement(labels[first], labels[second], margin)
        lines.append(f"{first} vs {second}: decisive agreement {ag['decisive_agreement']:.1%} "
                     f"of {ag['both_decisive']} pairs both call; outcome agreement "
                     f"{ag['agreement']:.1%}; correlation of p {ag['correlation']:.3f}")
        lines.append(f"  rows {first}, columns {second} ({' / '.join(OUTCOMES)}):")
        for k, row in zip(OUTCOMES, ag["table"]):
            lines.append(f"    {k:>3}: " + " ".join(f"{c:6d}" for c in row))
    return "\n".join(lines)


# -- judges ----------------------------------------------------------------------------------------

def judge_config(env_name: str, judge: str, args: argparse.Namespace) -> Config:
    """The Config the judge `judge` is built from: the scenario, `TIES=half`, the LLM keys."""
    return Config(env=env_name, judge=judge, ties="half", llm_url=args.llm_url,
                  llm_model=args.llm_model, llm_cache=args.llm_cache,
                  llm_concurrency=args.llm_concurrency, llm_timeout_s=args.llm_timeout)


def label(judge: Judge, fa, fb, ra, rb) -> np.ndarray:
    """`[P]` labels of `judge` on the pairs `fa, fb [P, F]`, `ra, rb [P]`: a host judge on the
    numpy arrays, an in-jit judge vmapped and jitted."""
    if judge.host:
        return np.asarray(judge.fn(fa, fb, ra, rb)[0])
    import jax

    p, _ = jax.jit(jax.vmap(judge.fn))(fa, fb, ra, rb)
    return np.asarray(p)


def parse_args(argv: Optional[List[str]] = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m experiments.judge_agreement",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="protoss_5_vs_5", help="combat scenario")
    parser.add_argument("--judges", default="rule,features",
                        help=f"comma-separated, two or more of {', '.join(registry.judge_names())}")
    parser.add_argument("--source", choices=("env", "synthetic"), default="env")
    parser.add_argument("--envs", type=int, default=64, help="parallel envs (source env)")
    parser.add_argument("--steps", type=int, default=400, help="steps per env (source env)")
    parser.add_argument("--episodes", type=int, default=512, help="episodes (source synthetic)")
    parser.add_argument("--pairs", type=int, default=512)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--margin", type=float, default=DEFAULT_MARGIN)
    parser.add_argument("--llm-url", default=None, help="LLM_URL; default $LLM_URL")
    parser.add_argument("--llm-model", default=None, help="LLM_MODEL; default $LLM_MODEL")
    parser.add_argument("--llm-cache", default=LLM_CACHE_OFF,
                        help="LLM_CACHE: a JSON-lines answer cache; default off (memory only)")
    parser.add_argument("--llm-concurrency", type=int, default=8)
    parser.add_argument("--llm-timeout", type=float, default=60.0)
    parser.add_argument("--serve-smollm2", action="store_true",
                        help="start SmolLM2-135M in-process (xllamacpp) and judge with it")
    args = parser.parse_args(argv)
    args.judges = [j.strip() for j in args.judges.split(",") if j.strip()]
    if len(args.judges) < 2:
        parser.error("--judges needs at least two judges")
    unknown = [j for j in args.judges if j not in registry.judge_names()]
    if unknown:
        parser.error(f"unknown judge(s) {', '.join(unknown)}; choose from {', '.join(registry.judge_names())}")
    return args


def main(argv: Optional[List[str]] = None) -> Dict[str, np.ndarray]:
    """Run the comparison, print the report; returns the labels by judge."""
    args = parse_args(argv)
    rng = np.random.default_rng(args.seed)
    start = time.monotonic()
    if args.source == "env":
        import envs

        env = envs.make(args.env, reward="sparse")
        feats, returns = env_episodes(env, args.envs, args.steps, args.seed)
        origin = f"{args.envs} envs x {args.steps} steps, built-in AI mixed with random actions"
    else:
        env = scenario_namespace(args.env, episode_length=200)
        feats = synthetic_features(rng, env.num_allies, env.num_enemies, args.episodes,
                                   env.episode_length, shields=env.race == "protoss")
        returns = sparse_returns(feats)
        origin = "synthetic features"
    a, b = sample_pairs(len(feats), args.pairs, rng)
    fa, fb, ra, rb = feats[a], feats[b], returns[a], returns[b]
    print(f"{args.env}: {len(feats)} episodes ({origin}; win rate {np.mean(feats[:, -1]):.1%}) "
          f"in {time.monotonic() - start:.1f} s")

    server, judges = None, {}
    try:
        if args.serve_smollm2 and "llm" in args.judges:
            from experiments.local_llm import LocalLlamaServer, smollm2_gguf_path

            server = LocalLlamaServer(smollm2_gguf_path(), n_parallel=1)
            args.llm_url, args.llm_model = server.start(), args.llm_model or "smollm2-135m"
        judges = {name: registry.get_judge(name, env, judge_config(args.env, name, args))
                  for name in args.judges}
        labels = {}
        for name, judge in judges.items():
            t = time.monotonic()
            labels[name] = label(judge, fa, fb, ra, rb)
            print(f"{name}: labelled {len(fa)} pairs in {time.monotonic() - t:.1f} s")
        print(format_report(args.judges, labels, args.margin))
        for name, judge in judges.items():
            stats = getattr(judge.fn, "last_stats", None)
            if stats is not None:
                shown = ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}"
                                  for k, v in sorted(stats.items()))
                where = f" ({judge.fn.model} at {judge.fn.url})" if hasattr(judge.fn, "url") else ""
                print(f"{name}{where}: {shown}")
    finally:
        for judge in judges.values():
            if hasattr(judge.fn, "close"):
                judge.fn.close()
        if server is not None:
            server.stop()
    return labels


if __name__ == "__main__":
    main(sys.argv[1:])
