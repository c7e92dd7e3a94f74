"""Every env family checks its own options (`OPTIONS`, `check_options`) before anything is built:
names, types and ranges, with an `OptionError` that names the option."""
import inspect

import pytest

import envs
from envs import combat, mamujoco, toy
from envs.core import OptionChoiceError, OptionError, UnknownNameError, UnknownOptionError

# each family module, one of its tasks, and the constructor arguments that are not options
FAMILIES = [
    (mamujoco, "hopper_3x1", mamujoco.MaMuJoCoEnv, {"self", "name", "task", "partition"}),
    (combat, "protoss_5_vs_5", combat.CombatEnv, {"self", "name"}),
    (toy, "toy_continuous", toy.ToyEnv, {"self", "name"}),
]


@pytest.mark.parametrize("module, task, cls, fixed", FAMILIES, ids=[f[1] for f in FAMILIES])
def test_every_family_lists_exactly_its_constructors_options(module, task, cls, fixed):
    assert set(envs._FAMILIES) == {m.__name__ for m, *_ in FAMILIES}
    params = set(inspect.signature(cls.__init__).parameters) - fixed
    assert set(module.OPTIONS) == params
    envs.check_options(task)   # no options: fine
    with pytest.raises(UnknownOptionError, match="is not an option of") as err:
        envs.check_options(task, frame_rate=30)
    assert isinstance(err.value, TypeError) and err.value.key == "frame_rate"
    assert set(err.value.valid) == params


@pytest.mark.parametrize("task, key, value, error", [
    ("hopper_3x1", "episode_length", "abc", OptionError),
    ("hopper_3x1", "episode_length", 0, OptionError),
    ("hopper_3x1", "agent_obsk", True, OptionError),
    ("hopper_3x1", "physics", "warp", OptionChoiceError),
    ("hopper_3x1", "reward", 1, OptionChoiceError),
    ("zerg_5_vs_5", "p_reflect", 1.5, OptionError),
    ("zerg_5_vs_5", "sequential_shots", "yes", OptionError),
    ("zerg_5_vs_5", "timeout_reward", float("nan"), OptionError),
    ("toy_discrete", "num_agents", 2.5, OptionError),
])
def test_a_bad_value_names_its_option(task, key, value, error):
    with pytest.raises(error) as err:
        envs.check_options(task, **{key: value})
    assert err.value.key == key and str(err.value).startswith(f"{key}={value!r} ")
    with pytest.raises(error):
        envs.make(task, **{key: value})   # make checks the same way


def test_good_values_pass_and_choices_are_unknown_names():
    envs.check_options("hopper_3x1", episode_length=1e3, agent_obsk=0, physics="native", reward="sparse")
    envs.check_options("hopper_3x1", episode_length=None)   # the task's own length
    envs.check_options("zerg_5_vs_5", p_reflect=1, timeout_reward=-0.5, sequential_shots=False)
    assert issubclass(OptionChoiceError, UnknownNameError) and issubclass(OptionError, ValueError)
