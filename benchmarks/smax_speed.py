"""JaxMARL SMAX env steps/s with random valid actions (run in the `.venv-bench` venv).

    .venv-bench/bin/python benchmarks/smax_speed.py smacv2_5_units 512 100 3

Same method as bench_combat.py: B envs under vmap, T steps in one lax.scan, heuristic enemy,
best of REPEATS timed calls after the compiling one. Prints one `RESULT` line.
"""
import sys
import time

import jax
import jax.numpy as jnp
from jaxmarl.environments.smax import HeuristicEnemySMAX, map_name_to_scenario


def random_valid_actions(key, avail):
    """`[..., A]` 0/1 -> `[...]` uniform over the available actions (inverse CDF, one uniform
    per agent: what `jax.random.choice(..., p=avail / avail.sum())` does).
    """
    cdf = jnp.cumsum(avail, axis=-1)
    u = jax.random.uniform(key, avail.shape[:-1]) * cdf[..., -1]
    return jnp.sum(cdf <= u[..., None], axis=-1).astype(jnp.int32)


def main(name: str, num_envs: int, steps: int, repeats: int) -> None:
    env = HeuristicEnemySMAX(scenario=map_name_to_scenario(name), use_self_play_reward=False,
                             walls_cause_death=True, see_enemy_actions=False)

    def run(key):
        key_reset, key_steps = jax.random.split(key)
        _, state = jax.vmap(env.reset)(jax.random.split(key_reset, num_envs))

        def body(state, key_step):
            key_act, key_env = jax.random.split(key_step)
            avail = jax.vmap(env.get_avail_actions)(state)
            actions = {
                agent: random_valid_actions(k, avail[agent])
                for k, agent in zip(jax.random.split(key_act, env.num_agents), env.agents)
            }
            _, state, rewards, _, _ = jax.vmap(env.step)(
                jax.random.split(key_env, num_envs), state, actions)
            return state, rewards[env.agents[0]].sum()

        state, rewards = jax.lax.scan(body, state, jax.random.split(key_steps, steps))
        return rewards.sum()

    run = jax.jit(run)
    start = time.perf_counter()
    run(jax.random.PRNGKey(0)).block_until_ready()
    compile_s = time.perf_counter() - start
    best = float("inf")
    for i in range(repeats):
        start = time.perf_counter()
        run(jax.random.PRNGKey(i + 1)).block_until_ready()
        best = min(best, time.perf_counter() - start)
    print(f"RESULT SMAX {name} B={num_envs} compile={compile_s:.1f}s "
          f"env-steps/s={num_envs * steps / best:.0f}")


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]))
