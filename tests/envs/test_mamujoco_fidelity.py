"""Fidelity of the MaMuJoCo envs against the real MaMuJoCo (gymnasium_robotics.mamujoco_v1).

For every task: run the reference (MuJoCo C, float64) along a random trajectory (actions rounded
to float32, the precision our actions have), then
- MJX (physics='faithful'): from each of its states (qpos, qvel, solver warm start) take one step
  with the same actions; compare every agent's observation (MaMuJoCo's order), the global state,
  the reward and the termination;
- native (physics='native', the same C engine): start from the reference's first state and run
  free, with the same actions; the carried float64 state must equal the reference's bit for bit
  at every step, and observations and rewards must agree to float32 round-off.
Resets are compared too: observations for several k, and the reset noise's distribution. Needs
the test extra (gymnasium, gymnasium-robotics).
"""
import filecmp
import functools
import os
import pathlib

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium_robotics import mamujoco_v1
from gymnasium_robotics.envs.multiagent_mujoco.obsk import build_obs

from envs import mamujoco
from envs.mamujoco.env import ASSETS
from fast_compile import compile_fast

SCENARIO = {"halfcheetah": "HalfCheetah", "hopper": "Hopper", "swimmer": "Swimmer",
            "reacher": "Reacher", "walker2d": "Walker2d", "ant": "Ant", "humanoid": "Humanoid",
            "humanoidstandup": "HumanoidStandup"}
# our shell-safe spellings of mamujoco_v1's partition names
PARTITION = {"9_8": "9|8"}
STEPS = 150
RESET_SAMPLES = 400
# one-step agreement from the reference's own state (float32 MJX vs float64 MuJoCo); measured
# worst case here: HalfCheetah obs max 2.3e-4 (velocities up to ~20), reward max 4e-6.
OBS_MEDIAN, OBS_P99, OBS_MAX = 1e-5, 1e-4, 1e-3
REWARD_MAX = 1e-4
# native physics: observations are float32 copies of MuJoCo's float64 values (round-off 6e-8
# relative), Reacher's sin/cos/fingertip are computed in float32; rewards are float32 sums.
NATIVE_OBS_RTOL, NATIVE_OBS_ATOL = 1e-6, 1e-6
NATIVE_REWARD_MAX = 1e-5
# HalfCheetah 6x1 shares 2x3's physics; its observations are checked on 2x3's stepped states.
# Ant's other partitions likewise on 2x4's (from the global state, which holds every feature an
# Ant agent observes), against mamujoco_v1's own obsk.build_obs of the reference's data
SHARED = {"ant_2x4": ("ant_2x4d", "ant_4x2")}
ONE_STEP_TASKS = tuple(n for n in mamujoco.NAMES
                       if n != "halfcheetah_6x1" and n not in sum(SHARED.values(), ()))


def reference(name, agent_obsk=1):
    robot, partition = name.split("_", 1)
    return mamujoco_v1.parallel_env(SCENARIO[robot], PARTITION.get(partition, partition),
                                    agent_obsk=agent_obsk)


def stack_actions(ma, env, acts):
    out = np.zeros((env.num_agents, env.action_size))
    for i, agent in enumerate(ma.possible_agents):
        out[i, : len(acts[agent])] = acts[agent]
    return out


@functools.lru_cache(maxsize=None)
def native_trajectory(name, steps=STEPS, seed=0):
    """States, actions and the reference's step outputs along a random trajectory."""
    ma = reference(name)
    env = mamujoco.make(name, physics="faithful")
    sa = ma.single_agent_env.unwrapped
    rng = np.random.default_rng(seed)
    ma.reset(seed=seed)
    rec = {k: [] for k in ("qpos", "qvel", "warm", "act", "obs", "state", "reward", "term",
                           "end", "obs_6x1", "before")}
    ma6 = reference("halfcheetah_6x1") if name == "halfcheetah_2x3" else None
    shared = {other: reference(other) for other in SHARED.get(name, ())}
    rec.update({f"obs_{other}": [] for other in shared})
    for t in range(steps):
        # float32-representable actions inside the action space (our envs take float32 actions
        # and clip them to it; Gymnasium's control cost charges them unclipped)
        acts = {a: rng.uniform(ma.action_space(a).low, ma.action_space(a).high,
                               ma.action_space(a).shape).astype(np.float32).astype(np.float64)
                for a in ma.possible_agents}
        rec["qpos"].append(sa.data.qpos.copy())
        rec["qvel"].append(sa.data.qvel.copy())
        rec["warm"].append(sa.data.qacc_warmstart.copy())
        # what the step's reward reads of the data before it (Ant: the torso xpos, which after
        # a step is the last RK4 stage's, not the state's)
        rec["before"].append(np.array(env.task.carry(sa.data)) if env.task.carry else np.zeros(0))
        rec["act"].append(stack_actions(ma, env, acts))
        obs, rew, term, trunc, _ = ma.step(acts)
        rec["obs"].append([obs[a] for a in ma.possible_agents])
        rec["state"].append(ma.state())
        rec["reward"].append(rew["agent_0"])
        rec["term"].append(term["agent_0"])
        rec["end"].append(term["agent_0"] or trunc["agent_0"])
        if ma6 is not None:
            ma6.single_agent_env.unwrapped.set_state(sa.data.qpos, sa.data.qvel)
            obs6 = ma6._get_obs()
            rec["obs_6x1"].append([obs6[a] for a in ma6.possible_agents])
        for other, ma_o in shared.items():   # the reference's own observation of its data
            rec[f"obs_{other}"].append([
                build_obs(sa.data, ma_o.k_dicts[i], ma_o.local_categories, ma_o.mujoco_globals,
                          ma_o.global_categories) for i in range(ma_o.num_agents)])
        if term["agent_0"] or trunc["agent_0"]:
            ma.reset(seed=seed + t + 1)
    ma.close()
    for ma_o in shared.values():
        ma_o.close()
    ragged = ("obs", "obs_6x1") + tuple(f"obs_{o}" for o in shared)  # per-agent sizes differ
    return env, {k: v if k in ragged else np.array(v) for k, v in rec.items()}


# Known failure (measured 2026-12-18): Ant's MJX one step misses mamujoco_v1 (obs median fine,
# p99 0.15 on agent 0's observation). MJX's own departure, at the feet's frictional contacts
# (pyramidal cone; frictionless or elliptic-cone contacts agree): benchmarks/ant_mjx_diagnosis.py,
# docs/envs.md. Native Ant matches bit for bit.
# The Humanoids' XML asks for the PGS solver, which MJX lacks: on MJX they use Newton
# (envs.mamujoco.env.mjx_solvable), and their one step misses too (benchmarks/mjx_fidelity.py,
# 2026-12-22: humanoid agent 1 obs p99 3.2e-4, reward max 1.1e-4; standup agent 0 p99 5.9e-4).
MJX_KNOWN_FAILURES = {
    "ant_2x4": "Ant MJX one step: obs p99 0.15 off mamujoco_v1 (MJX's pyramidal-cone contacts)",
    "humanoid_9_8": "Humanoid MJX one step: obs p99 3.2e-4 off mamujoco_v1 (Newton, not the XML's PGS)",
    "humanoidstandup_9_8": "HumanoidStandup MJX one step: obs p99 5.9e-4 off mamujoco_v1 (Newton, not PGS)",
}


# Every MJX one step runs in `make test-long` (.ci/run runs it after make test): each is a separate
# MJX compile of 30-70 s on 2 cores (Ant's and the Humanoids' ~2-2.5 min), the largest share of
# make test's time when they sat in it, while on CPU the envs run native physics, whose free runs
# below stay in make test (but for the two Humanoids, the largest models, ~35 s each).
MJX_ONE_STEP_PARAMS = [pytest.param(n, marks=pytest.mark.long) for n in ONE_STEP_TASKS]
LONG_NATIVE = ("humanoid_9_8", "humanoidstandup_9_8")
NATIVE_PARAMS = [pytest.param(n, marks=pytest.mark.long) if n in LONG_NATIVE else n
                 for n in ONE_STEP_TASKS]


def mjx_one_step(name):
    """`(env, rec, out)`: our faithful env's one step from each reference state of `name`
    (`out`: the stepped EnvStates), beside the reference's trajectory `rec`."""
    env, rec = native_trajectory(name)

    def step_from(qpos, qvel, warm, act, before):
        state = env.reset_to(jax.random.PRNGKey(0), qpos, qvel)
        internal = state.internal.replace(warmstart=warm)
        if env.task.carry is not None:
            internal = internal.replace(before=before)
        return env.step(state.replace(internal=internal), act)

    args = [jnp.asarray(np.array(rec[k]), jnp.float32)
            for k in ("qpos", "qvel", "warm", "act", "before")]
    out = jax.device_get(compile_fast(jax.vmap(step_from), *args)(*args))
    return env, rec, out


@pytest.fixture(scope="module", params=MJX_ONE_STEP_PARAMS)
def one_step(request):
    """Our faithful env's one step from each reference state, beside the reference."""
    return (request.param,) + mjx_one_step(request.param)


def assert_close(err, what):
    err = np.abs(err)
    assert np.median(err) < OBS_MEDIAN, (what, np.median(err))
    assert np.quantile(err, 0.99) < OBS_P99, (what, np.quantile(err, 0.99))
    assert err.max() < OBS_MAX, (what, err.max())


def expect_known_mjx_failure(name, request):
    """A task whose MJX one step is known to miss the bounds: the two tests comparing MJX-stepped
    observations with the reference are strict xfails (they fail the day the task meets them)."""
    if name in MJX_KNOWN_FAILURES:
        request.applymarker(pytest.mark.xfail(strict=True, reason=MJX_KNOWN_FAILURES[name]))


def test_one_step_matches_mamujoco(one_step, request):
    name, env, rec, out = one_step
    expect_known_mjx_failure(name, request)
    for i in range(env.num_agents):
        ref = np.array([o[i] for o in rec["obs"]])
        assert ref.shape[1] == env.obs_sizes[i]
        assert_close(out.final_obs[:, i, : env.obs_sizes[i]] - ref, f"{name} agent {i} obs")
    assert_close(out.final_global_state - np.array(rec["state"]), f"{name} global state")
    reward_err = np.abs(out.metrics["episode_return"] - np.array(rec["reward"]))
    assert reward_err.max() < REWARD_MAX, (name, reward_err.max())
    np.testing.assert_array_equal(out.terminated, np.array(rec["term"]))
    assert not out.truncated.any() and not out.metrics["nan_reset"].any()


def native_free_run(name):
    """`(env, rec, ref_rows, restart, out)`: our native env run free from the reference's first
    state under the reference's actions; where the reference reset (a hopper fall), our state is
    set to the reference's new state. `out`: `(obs, global state, reward, terminated, rows)`
    per step."""
    _, rec = native_trajectory(name)
    env = mamujoco.make(name, physics="native")
    ref_rows = env.native.rows_of_f64(rec["qpos"], rec["qvel"], rec["warm"])
    restart = np.concatenate([[True], rec["end"][:-1]])
    f32 = lambda k: jnp.asarray(rec[k], jnp.float32)  # noqa: E731

    def run(rows, qpos, qvel, acts, restart):
        def body(state, x):
            rows_t, qpos_t, qvel_t, act_t, restart_t = x
            start = env.reset_to(jax.random.PRNGKey(0), qpos_t, qvel_t)
            start = start.replace(internal=start.internal.replace(rows=rows_t))
            state = jax.tree_util.tree_map(lambda a, b: jnp.where(restart_t, a, b), start, state)
            state = env.step(state, act_t)
            return state, (state.final_obs, state.final_global_state, state.reward,
                           state.terminated, state.internal.rows)
        first = env.reset_to(jax.random.PRNGKey(0), qpos[0], qvel[0])
        return jax.lax.scan(body, first, (rows, qpos, qvel, acts, restart))[1]

    args = (jnp.asarray(ref_rows), f32("qpos"), f32("qvel"), f32("act"), jnp.asarray(restart))
    out = jax.device_get(compile_fast(run, *args)(*args))
    return env, rec, ref_rows, restart, out


@pytest.fixture(scope="module", params=NATIVE_PARAMS)
def native_run(request):
    """`native_free_run` of each task."""
    return (request.param,) + native_free_run(request.param)


def test_native_runs_free_on_mamujocos_trajectory(native_run):
    name, env, rec, ref_rows, restart, (obs, gstate, reward, term, rows) = native_run
    # the carried float64 state (qpos, qvel, warm start; not the clock) is the reference's,
    # bit for bit, at every step that continues an episode
    cont = ~restart[1:]
    assert cont.sum() >= STEPS - 20
    np.testing.assert_array_equal(rows[:-1][cont][:, 2:], ref_rows[1:][cont][:, 2:])
    for i in range(env.num_agents):
        ref = np.array([o[i] for o in rec["obs"]])
        np.testing.assert_allclose(obs[:, i, : env.obs_sizes[i]], ref, rtol=NATIVE_OBS_RTOL,
                                   atol=NATIVE_OBS_ATOL, err_msg=f"{name} agent {i}")
    np.testing.assert_allclose(gstate, rec["state"], rtol=NATIVE_OBS_RTOL, atol=NATIVE_OBS_ATOL)
    assert np.abs(reward - rec["reward"]).max() < NATIVE_REWARD_MAX, np.abs(reward - rec["reward"]).max()
    np.testing.assert_array_equal(term, rec["term"])


# the robots whose -v5 task ends an episode when the robot is unhealthy
TERMINATING = ("hopper_", "walker2d_", "ant_", "humanoid_")


def test_only_unhealthy_robots_terminate_and_their_falls_are_exercised(one_step):
    name, _, rec, out = one_step
    falls = int(np.sum(rec["term"]))
    if name.startswith(("hopper", "walker2d")):
        # terminal steps pay no alive bonus: the reward comparison above includes them
        assert 0 < falls < STEPS // 10, "a random hopper or walker should fall a few times"
    elif not name.startswith(TERMINATING):
        assert falls == 0 and not out.terminated.any()


def test_halfcheetah_6x1_observes_the_stepped_state(one_step):
    name, env, rec, out = one_step
    if name != "halfcheetah_2x3":
        return
    env6 = mamujoco.make("halfcheetah_6x1", physics="faithful")
    obs6, gstate6 = jax.vmap(env6.observe_qpos_qvel)(out.internal.qpos, out.internal.qvel)
    for i in range(env6.num_agents):
        ref = np.array([o[i] for o in rec["obs_6x1"]])
        assert_close(np.asarray(obs6)[:, i, : env6.obs_sizes[i]] - ref, f"6x1 agent {i} obs")
    np.testing.assert_array_equal(gstate6, out.final_global_state)


def observe_from_global_state(env, other, gstate):
    """`other`'s observations `[T, N, obs]` (other: a partition of env's robot) gathered from
    env's global states `[T, state_size]`: every feature an agent observes is in the state."""
    used = set(np.unique(other._obs_index)) - {other._zero_slot}
    assert used <= set(env._global_index.tolist()), sorted(used - set(env._global_index.tolist()))
    f = np.zeros((len(gstate), env._zero_slot + 1), np.float32)
    f[:, env._global_index] = gstate
    return f[:, other._obs_index]


def check_shared_partitions(name, env, rec, gstate, mjx):
    for other in SHARED.get(name, ()):
        env_o = mamujoco.make(other, physics="faithful")
        obs = observe_from_global_state(env, env_o, np.asarray(gstate))
        for i in range(env_o.num_agents):
            ref = np.array([o[i] for o in rec[f"obs_{other}"]])
            assert ref.shape[1] == env_o.obs_sizes[i], (other, i)
            if mjx:
                assert_close(obs[:, i, : env_o.obs_sizes[i]] - ref, f"{other} agent {i} obs")
            else:
                np.testing.assert_allclose(obs[:, i, : env_o.obs_sizes[i]], ref,
                                           rtol=NATIVE_OBS_RTOL, atol=NATIVE_OBS_ATOL,
                                           err_msg=f"{other} agent {i}")


def test_shared_partitions_observe_the_mjx_stepped_state(one_step, request):
    name, env, rec, out = one_step
    if name not in SHARED:
        return
    expect_known_mjx_failure(name, request)
    check_shared_partitions(name, env, rec, out.final_global_state, mjx=True)


def test_shared_partitions_observe_the_native_stepped_state(native_run):
    name, env, rec, _, _, (_, gstate, *_) = native_run
    check_shared_partitions(name, env, rec, gstate, mjx=False)


@pytest.mark.parametrize("name", mamujoco.NAMES)
def test_reset_observations_match_for_every_k(name):
    base = mamujoco.make(name, physics="faithful")
    ma = reference(name)
    ma.reset(seed=7)
    data = ma.single_agent_env.unwrapped.data
    qpos, qvel = data.qpos.copy(), data.qvel.copy()
    ma.close()
    d = compile_fast(base.data_of, qpos.astype(np.float32), qvel.astype(np.float32))(qpos, qvel)
    for agent_obsk in (0, 1, 2, 3):
        ma = reference(name, agent_obsk)
        obs, _ = ma.reset(seed=7)
        env = mamujoco.make(name, agent_obsk=agent_obsk)
        ours, gstate = env.observe(d)
        for i, agent in enumerate(ma.possible_agents):
            assert env.obs_sizes[i] == ma.observation_space(agent).shape[0], (agent_obsk, i)
            np.testing.assert_allclose(ours[i, : env.obs_sizes[i]], obs[agent], atol=1e-6)
            np.testing.assert_array_equal(ours[i, env.obs_sizes[i]: max(env.obs_sizes)], 0.0)
        np.testing.assert_allclose(gstate, ma.state(), atol=1e-6)
        assert env.action_sizes == tuple(ma.action_space(a).shape[0] for a in ma.possible_agents)
        ma.close()


@pytest.mark.parametrize("name", ["halfcheetah_2x3", "hopper_3x1", "swimmer_2x1", "reacher_2x1",
                                  "walker2d_2x3", "ant_2x4", "humanoid_9_8", "humanoidstandup_9_8"])
def test_reset_noise_matches_gymnasium(name):
    ma = reference(name)
    sa = ma.single_agent_env.unwrapped
    ref_q, ref_v = [], []
    for seed in range(RESET_SAMPLES):
        ma.reset(seed=seed)
        ref_q.append(sa.data.qpos.copy())
        ref_v.append(sa.data.qvel.copy())
    ma.close()
    env = mamujoco.make(name)
    keys = jax.random.split(jax.random.PRNGKey(0), RESET_SAMPLES)
    qpos, qvel = jax.vmap(env.task.sample_reset, (0, None, None))(keys, env.qpos0, env.qvel0)
    np.testing.assert_allclose(env.qpos0, sa.init_qpos, atol=1e-7)
    np.testing.assert_allclose(env.qvel0, sa.init_qvel, atol=1e-7)
    for ours, ref in ((qpos, np.array(ref_q)), (qvel, np.array(ref_v))):
        ours = np.asarray(ours)
        # same centre and spread, per coordinate (uniform / normal noise of the -v5 envs)
        np.testing.assert_allclose(ours.std(0), ref.std(0), rtol=0.2, atol=1e-6)
        np.testing.assert_allclose(ours.mean(0), ref.mean(0), atol=0.2 * ref.std(0).max() + 1e-6)
        spread = 3 * ref.std(0) + 1e-6
        assert np.all(ours.min(0) >= ref.min(0) - spread) and np.all(ours.max(0) <= ref.max(0) + spread)
    if name == "reacher_2x1":  # the goal lies in the disc of radius 0.2
        assert np.all(np.linalg.norm(np.asarray(qpos)[:, -2:], axis=1) < 0.2)


def test_assets_are_gymnasiums_models():
    upstream = pathlib.Path(gymnasium.__file__).parent / "envs" / "mujoco" / "assets"
    for task in mamujoco.tasks.TASKS.values():
        assert filecmp.cmp(os.path.join(ASSETS, task.xml), upstream / task.xml, shallow=False)
