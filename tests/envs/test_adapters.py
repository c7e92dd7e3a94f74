"""The adapters (envs/adapters): PettingZoo's own API and seed tests on every task, the adapters'
outputs against the env contract, and the JaxMARL interface under jit/vmap (JaxMARL's own
training functions run in the benchmark venv: `make bench-jaxmarl`).

Compile time dominates: every PettingZoo adapter of a task shares one pair of jitted programs
(compiled at XLA's lowest optimisation level), built with short episodes so that a few cycles
cross episode ends and resets.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

import envs
import envs.adapters
from envs.adapters import pettingzoo_env

FAST = {"xla_backend_optimization_level": 0}
EPISODE = 4     # episode_length override: the API test's cycles cross episode ends
CYCLES = 10


def adapter(name, **kwargs):
    return envs.adapters.pettingzoo(name, compiler_options=FAST, episode_length=EPISODE, **kwargs)


def programs(name):
    """The (env, reset, step) that `adapter(name)` uses (the same cached, compiled functions)."""
    return pettingzoo_env._programs(name, (("episode_length", EPISODE),), tuple(FAST.items()))


@pytest.mark.parametrize("name", envs.names())
def test_pettingzoo_api_and_seed(name):
    par_env = adapter(name)
    parallel_api_test(par_env, num_cycles=CYCLES)
    parallel_seed_test(lambda: adapter(name), num_cycles=CYCLES)

    env = par_env.env
    obs, infos = par_env.reset(seed=1)
    assert par_env.possible_agents == [f"agent_{i}" for i in range(env.num_agents)]
    assert par_env.agents == par_env.possible_agents
    for i, agent in enumerate(par_env.agents):
        assert par_env.observation_space(agent).contains(obs[agent])
        assert set(infos[agent]) >= {"episode_return", "episode_length"}
        if env.discrete:
            mask = infos[agent]["action_mask"]
            assert mask.dtype == np.int8 and mask.shape == (env.num_actions,) and mask.any()
        else:
            assert par_env.action_space(agent).shape == (env.action_sizes[i],)
    assert par_env.state_space.contains(par_env.state())
    if hasattr(env, "model"):  # MaMuJoCo: the action Box is the actuators' control range
        for actuator, flat in enumerate(env._act_index):   # ctrl[actuator] = actions[i, j]
            i, j = divmod(int(flat), env.action_size)
            box = par_env.action_space(par_env.agents[i])
            np.testing.assert_array_equal([box.low[j], box.high[j]],
                                          env.model.actuator_ctrlrange[actuator].astype(np.float32))


@pytest.mark.parametrize("name", ["protoss_5_vs_5", "hopper_3x1"])
def test_pettingzoo_is_the_contract(name):
    """Same seed, same actions: the adapter returns the contract's reached observation, global
    state, reward and flags, and its masks; the episode's last step is not the auto-reset's."""
    par_env = adapter(name)
    env, reset, step = programs(name)
    obs, infos = par_env.reset(seed=3)
    state, _ = reset(jax.random.split(jax.random.PRNGKey(3))[1])
    np.testing.assert_array_equal(obs["agent_0"], np.asarray(state.obs[0]))
    rng = np.random.default_rng(0)
    for t in range(EPISODE):
        if env.discrete:
            np.testing.assert_array_equal(infos["agent_1"]["action_mask"],
                                          np.asarray(state.avail_actions[1]))
            actions = {a: rng.choice(np.flatnonzero(infos[a]["action_mask"])) for a in obs}
        else:
            actions = {a: rng.uniform(-1, 1, par_env.action_space(a).shape) for a in obs}
        obs, rewards, terms, truncs, infos = par_env.step(actions)
        state, _ = step(state, par_env._joint_action(actions))
        for i, agent in enumerate(par_env.possible_agents):
            np.testing.assert_array_equal(obs[agent], np.asarray(state.final_obs[i]))
        np.testing.assert_array_equal(par_env.state(), np.asarray(state.final_global_state))
        assert rewards["agent_0"] == pytest.approx(float(state.reward))
        assert terms["agent_0"] == bool(state.terminated)
        assert truncs["agent_0"] == bool(state.truncated)
        if bool(state.done):
            assert par_env.agents == []
            assert not np.array_equal(np.asarray(state.final_obs), np.asarray(state.obs))
            break
    assert bool(state.done), f"no episode end within episode_length={EPISODE} steps"


def test_pettingzoo_mask_in_observation():
    """`action_mask='observation'`: Dict observations, and PettingZoo's test samples masked
    actions from them."""
    par_env = adapter("terran_5_vs_5", action_mask="observation")
    parallel_api_test(par_env, num_cycles=CYCLES)
    obs, infos = par_env.reset(seed=0)
    assert "action_mask" not in infos["agent_0"]
    assert par_env.observation_space("agent_0").contains(obs["agent_0"])
    assert set(obs["agent_0"]) == {"observation", "action_mask"}


def test_pettingzoo_errors():
    with pytest.raises(ValueError, match="render_mode"):
        adapter("toy_continuous", render_mode="human")
    with pytest.raises(ValueError, match="action_mask"):
        adapter("toy_discrete", action_mask="nowhere")
    par_env = adapter("toy_continuous")
    with pytest.raises(RuntimeError, match="reset"):
        par_env.step({})
    par_env.reset(seed=0)
    with pytest.raises(KeyError, match="agent_1"):
        par_env.step({"agent_0": np.zeros(2)})
    with pytest.raises(ValueError, match="shape"):
        par_env.step({"agent_0": np.zeros(2), "agent_1": np.zeros(2)})
    discrete = adapter("toy_discrete")
    discrete.reset(seed=0)
    with pytest.raises(ValueError, match="in \\[0, 3\\)"):
        discrete.step({"agent_0": 3, "agent_1": 0})


def test_jaxmarl_names_and_spaces():
    """JaxMARL's names (SMAX's `ally_i` for combat, MABrax's `agent_i` otherwise) and spaces."""
    combat = envs.adapters.jaxmarl("protoss_5_vs_5")
    assert combat.agents == [f"ally_{i}" for i in range(5)] and combat.num_allies == 5
    assert combat.action_space("ally_0").n == combat.env.num_actions
    assert combat.state_size == combat.env.state_size
    cheetah = envs.adapters.jaxmarl("halfcheetah_2x3")
    assert cheetah.agents == ["agent_0", "agent_1"]
    assert [cheetah.action_space(a).shape for a in cheetah.agents] == [(3,), (3,)]
    assert cheetah.observation_space("agent_1").shape == (cheetah.env.obs_size,)


@pytest.mark.parametrize("name", ["toy_discrete", "toy_continuous"])
def test_jaxmarl_interface(name):
    """Dict observations with `world_state`, masks, dones with `__all__`, per-agent infos, under
    jit(vmap); the key passed to `step` drives the auto-reset; `reset_state` is honoured."""
    jm = envs.adapters.jaxmarl(name, episode_length=1)  # every step ends an episode
    env, n = jm.env, jm.num_agents
    assert jm.agents == [f"agent_{i}" for i in range(n)]
    first = jm.agents[0]

    def act(key, state):
        keys = jax.random.split(key, n)
        if env.discrete:
            avail = jm.get_avail_actions(state)
            return {a: jax.random.categorical(k, jnp.log(avail[a].astype(jnp.float32)))
                    for a, k in zip(jm.agents, keys)}
        return {a: jm.action_space(a).sample(k) for a, k in zip(jm.agents, keys)}

    def one_step(key, step_key):
        obs0, state = jm.reset(key)
        actions = act(step_key, state)
        obs, nxt, rewards, dones, infos = jm.step(step_key, state, actions)
        _, given, _, _, _ = jm.step(step_key, state, actions, reset_state=state)
        return obs0, state, obs, nxt, rewards, dones, infos, given, jm.get_avail_actions(nxt)

    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    run = jax.jit(jax.vmap(one_step, in_axes=(0, None)), compiler_options=FAST)
    obs0, state, obs, nxt, rewards, dones, infos, given, avail = run(keys[:3], keys[3])
    assert set(obs0) == set(jm.agents) | {"world_state"}
    assert obs0[first].shape == (3, env.obs_size)
    np.testing.assert_array_equal(obs0["world_state"], state.global_state)
    np.testing.assert_array_equal(obs["world_state"], nxt.global_state)
    assert set(dones) == set(jm.agents) | {"__all__"} and bool(jnp.all(dones["__all__"]))
    assert rewards[jm.agents[-1]].shape == (3,)
    assert infos and all(v.shape == (3, n) for v in infos.values())
    assert avail[first].dtype == jnp.uint8 and avail[first].shape == (3, env.num_actions)
    # the envs started apart; their auto-resets used the one step key, so they agree
    assert not np.array_equal(obs0[first][0], obs0[first][1])
    np.testing.assert_array_equal(obs[first][0], obs[first][1])
    np.testing.assert_array_equal(given.obs, state.obs)  # reset to the given state
    assert jm.observation_space(first).shape == (env.obs_size,)
