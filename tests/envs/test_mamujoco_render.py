"""MaMuJoCo frames off screen (`envs/mamujoco/render.py`): each task renders frames that are
not blank and change as the robot moves; GIF written, MP4 refused with a sentence when
imageio-ffmpeg is missing. Skipped, with the reason, only where no OpenGL context can be made."""
import mujoco
import numpy as np
import pytest
from PIL import Image, ImageSequence

import envs
from envs.mamujoco import render

TASKS = ("halfcheetah_2x3", "hopper_3x1", "swimmer_2x1", "reacher_2x1", "walker2d_2x3",
         "ant_2x4", "humanoid_9_8", "humanoidstandup_9_8")
W, H, STEPS = 64, 48, 40


def _gl_or_skip():
    try:
        mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), height=H, width=W).close()
    except Exception as err:   # the message render.make_renderer gives users
        pytest.skip(f"no OpenGL context for off screen rendering ({type(err).__name__}: {err}); "
                    f"{render.GL_HINT}")


def _trajectory(env, steps):
    """qpos/qvel of a few C MuJoCo steps under random controls (no jit compile needed)."""
    data = mujoco.MjData(env.model)
    rng = np.random.default_rng(0)
    qpos, qvel = [], []
    for _ in range(steps):
        qpos.append(data.qpos.copy())
        qvel.append(data.qvel.copy())
        data.ctrl[:] = rng.uniform(-1, 1, env.model.nu)
        for _ in range(env.task.frame_skip):
            mujoco.mj_step(env.model, data)
    return np.asarray(qpos, np.float32), np.asarray(qvel, np.float32)


@pytest.mark.parametrize("name", TASKS)
def test_frames_are_not_blank_and_change_over_time(name):
    _gl_or_skip()
    env = envs.make(name)
    qpos, qvel = _trajectory(env, STEPS)
    frames = render.render_frames(env, qpos[::STEPS // 4], qvel[::STEPS // 4], W, H)
    assert frames.shape == (4, H, W, 3) and frames.dtype == np.uint8
    for frame in frames:
        assert frame.std() > 10 and len(np.unique(frame.reshape(-1, 3), axis=0)) > 20   # a scene
    moved = np.abs(frames[-1].astype(int) - frames[0].astype(int)).mean()
    assert moved > 1.0, f"{name}: first and last frames nearly equal ({moved:.2f})"


def test_gif_written_with_caption_and_mp4_needs_ffmpeg(tmp_path):
    _gl_or_skip()
    env = envs.make("halfcheetah_2x3")
    qpos, qvel = _trajectory(env, 3)
    frames = render.caption(render.render_frames(env, qpos, qvel, W, H), "return 1.0")
    render.write_video(tmp_path / "a.gif", frames, render.frames_per_second(env))
    read = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(Image.open(tmp_path / "a.gif"))]
    assert len(read) == 3 and read[0].shape == (H, W, 3)
    assert render.frames_per_second(env) == 20.0 and render.frame_stride(envs.make("hopper_3x1")) == 5
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        with pytest.raises(ValueError, match="imageio-ffmpeg"):
            render.write_video(tmp_path / "a.mp4", frames, 20.0)
    with pytest.raises(ValueError, match=".gif or .mp4"):
        render.write_video(tmp_path / "a.avi", frames, 20.0)
