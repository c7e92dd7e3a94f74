"""experiments/random_policy.py: the floor a learnability check must clear, on the toy task."""
import numpy as np

from experiments import random_policy


def test_random_and_zero_policies_count_every_finished_episode(capsys):
    returns = random_policy.measure("toy_continuous", num_envs=4, seed=0)
    for policy, r in returns.items():
        # every env's first episode ends within one episode length (success or the time limit)
        assert len(r) >= 4, policy
        assert np.all(np.isfinite(r)) and np.all(r <= 0), policy   # the toy reward is -|error|
    # the zero action never moves: no success, one time-out per env, a full-length return
    assert len(returns["zero"]) == 4
    random_policy.main(["TASKS=toy_continuous", "ENVS=4"])
    row = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| toy_")]
    assert len(row) == 1 and row[0].count("|") == 6
