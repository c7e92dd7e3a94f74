"""Two jitted iterations on the MaMuJoCo tasks test_variants_mamujoco.py leaves out: IMAP and its
round-robin share of the other sparse-reward variants on each (variant_runs.variants_for)."""
import pytest

from variant_runs import MAMUJOCO_MORE, check_variant_run, run_every_variant


@pytest.mark.parametrize("env_name", MAMUJOCO_MORE)
def test_every_variant_on_mamujoco_task(env_name):
    for name, run in run_every_variant(env_name).items():
        check_variant_run(name, *run)
