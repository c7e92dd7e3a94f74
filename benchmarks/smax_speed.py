"""JaxMARL SMAX env steps/s with random valid actions (run in the `.venv-bench` venv).

    .venv-bench/bin/python benchmarks/smax_speed.py smacv2_5_units 512 100 3

Same method as bench_combat.py: B envs under vmap, T steps in one lax.scan, heuristic enemy,
best of REPEATS timed calls after the compiling one. Prints one `RESULT` line.
"""
import sys

import jax
from jaxmarl.environments.smax import HeuristicEnemySMAX, map_name_to_scenario
from timing import random_valid_actions, time_compiled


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

    compile_s, best = time_compiled(jax.jit(run), repeats)
    print(f"RESULT SMAX {name} B={num_envs} compile={compile_s:.1f}s "
          f"env-steps/s={num_envs * steps / best:.0f}")


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]))
