"""Every variant (`algorithms.VARIANTS`, so a new one is picked up with no edit), two jitted
iterations on every MaMuJoCo task; one compiled rollout per task and env reward mode. The tasks are
split over this file and test_variants_mamujoco_more.py so that pytest-xdist (`--dist loadfile`)
compiles them on both workers."""
import pytest

import envs
from variant_runs import MAMUJOCO_MORE, check_variant_run, run_every_variant

TASKS = ["halfcheetah_2x3", "hopper_3x1"]


def test_the_two_files_cover_every_mamujoco_task():
    every = {name for name in envs.names() if envs.family_of(name) == "envs.mamujoco"}
    assert set(TASKS) | set(MAMUJOCO_MORE) == every and not set(TASKS) & set(MAMUJOCO_MORE)


@pytest.mark.parametrize("env_name", TASKS)
def test_every_variant_on_mamujoco_task(env_name):
    for name, run in run_every_variant(env_name).items():
        check_variant_run(name, *run)
