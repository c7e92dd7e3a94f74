"""Every variant, two jitted iterations on the combat grid: one scenario per race, and between
them every size (5 vs 5, 10 vs 10, 10 vs 11 with SMACv2's extra enemy), a Latin square over the
nine scenarios rather than all nine, because each scenario is a separate compile per variant; all
variants on protoss_5_vs_5, IMAP and a round-robin share of the other sparse-reward variants on the
other two (variant_runs.variants_for), which run in make test-long.
Episodes are cut at 4 steps, so (almost) every game is an undecided 0 vs 0 and the rule judge
would label nothing: the feature judge labels the pairs here (as recommended early on combat)."""
import pytest

import envs
from variant_runs import COMBAT_SCENARIOS as SCENARIOS
from variant_runs import DENSE_REWARD_TASKS, check_coverage, check_variant_run, run_every_variant


def test_the_scenarios_cover_every_race_and_size():
    combat = [name for name in envs.names() if envs.family_of(name) == "envs.combat"]
    assert set(SCENARIOS) <= set(combat)
    races = {name.split("_", 1)[0] for name in combat}
    sizes = {name.split("_", 1)[1] for name in combat}
    assert {s.split("_", 1)[0] for s in SCENARIOS} == races
    assert {s.split("_", 1)[1] for s in SCENARIOS} == sizes
    # the dense-reward variants run on one scenario here (variant_runs.DENSE_REWARD_TASKS)
    assert SCENARIOS[0] == DENSE_REWARD_TASKS[1] == "protoss_5_vs_5"
    check_coverage(SCENARIOS)


# the 10 vs 10 and 10 vs 11 scenarios (~45 s each) in make test-long, which .ci/run runs
@pytest.mark.parametrize("env_name", [SCENARIOS[0]] + [pytest.param(n, marks=pytest.mark.long) for n in SCENARIOS[1:]])
def test_every_variant_on_combat_scenario(env_name):
    runs = run_every_variant(env_name, ["JUDGE=features"])
    for name, run in runs.items():
        check_variant_run(name, *run)
