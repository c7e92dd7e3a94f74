"""A quiet start: importing the trainer and building a MaMuJoCo env prints none of MuJoCo's
harmless noise (the missing optional Warp backend, the deprecated `settotalmass` attribute),
while other MuJoCo warnings still get through."""
import subprocess
import sys

from envs.mamujoco import quiet

SCRIPT = "import imap_jax.train, envs; envs.make('halfcheetah'); envs.make('hopper'); print('built')"


def test_import_and_make_print_no_mujoco_noise():
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    text = out.stdout + out.stderr
    assert "built" in out.stdout
    assert "Failed to import" not in text and "warp" not in text
    assert "settotalmass" not in text


def test_other_mujoco_warnings_are_passed_on(capsys):
    seen = []
    quiet.pass_on(["compiler attribute 'settotalmass' is deprecated and will be removed", "Nan, Inf or huge value"],
                  seen.append)
    assert seen == ["Nan, Inf or huge value"]
    quiet.pass_on(["something else"])
    assert "WARNING: something else" in capsys.readouterr().err
