"""Every variant (`algorithms.VARIANTS`, so a new one is picked up with no edit), two jitted
iterations on MaMuJoCo tasks: all of them on halfcheetah_2x3, IMAP and a round-robin share of the
other sparse-reward variants on each other task (variant_runs.variants_for); one compiled rollout per
task and env reward mode. The tasks are split over this file and test_variants_mamujoco_more.py so
that pytest-xdist (`--dist loadfile`) compiles them on both workers."""
import pytest

import envs
from variant_runs import (DENSE_REWARD_TASKS, FAMILY_TASKS, MAMUJOCO_MORE, MAMUJOCO_TASKS, check_coverage,
                          check_variant_run, run_every_variant)

# the robots added for JaxMARL users (issue 30) are covered by tests/envs (contract, fidelity
# against mamujoco_v1, adapters); every variant's training on each of them is not run here
ENV_TESTS_ONLY = ("walker2d_", "ant_", "humanoid_", "humanoidstandup_")


def test_the_two_files_cover_every_mamujoco_task_and_variant():
    every = {name for name in envs.names() if envs.family_of(name) == "envs.mamujoco"
             and not name.startswith(ENV_TESTS_ONLY)}
    assert set(MAMUJOCO_TASKS) | set(MAMUJOCO_MORE) == every and not set(MAMUJOCO_TASKS) & set(MAMUJOCO_MORE)
    assert FAMILY_TASKS["mamujoco"][0] == DENSE_REWARD_TASKS[0] == "halfcheetah_2x3"
    check_coverage(FAMILY_TASKS["mamujoco"])


@pytest.mark.parametrize("env_name", MAMUJOCO_TASKS)
def test_every_variant_on_mamujoco_task(env_name):
    for name, run in run_every_variant(env_name).items():
        check_variant_run(name, *run)
