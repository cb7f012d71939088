"""VideoRecorder (simulate's on_step callback) and render_log_video: files that read back with the frames expected."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from idmpc.closedloop import simulate
from idmpc.closedloop.log import Log
from idmpc.closedloop.mujoco_plant import MujocoPlant
from idmpc.closedloop.video import VideoRecorder, mp4_available, render_log_video
from idmpc.robot import planar_arm

imageio = pytest.importorskip("imageio.v2", reason="imageio is needed to read the videos back")

W, H = 160, 120


@pytest.fixture(scope="module")
def arm():
    return planar_arm(4, passive=[3])


@pytest.fixture
def plant(arm):
    """A MuJoCo plant that can render, or a skip if EGL/OpenGL is really unavailable here."""
    p = MujocoPlant(arm)
    try:
        p.render(W, H)
    except Exception as exc:
        p.close()
        text = f"{type(exc).__name__} {exc}".lower()
        if "gl" in text or "context" in text or "display" in text:
            pytest.skip(f"offscreen rendering (MUJOCO_GL=egl) unavailable: {exc}")
        raise
    yield p
    p.close()


class _HoldTorque:
    """A stand-in controller: constant torque on the actuated joints (the test is about the video)."""

    def __init__(self, nv):
        self.u = np.zeros(nv)
        self.u[0] = 2.0
        self.info = SimpleNamespace(residual_norm=0.0, gmres_residual=0.0)

    def init(self, t, q, v):
        pass

    def update(self, t, q, v):
        return self.u


def _count_frames(path) -> int:
    reader = imageio.get_reader(str(path))
    try:
        return sum(1 for _ in reader)
    finally:
        reader.close()


def _first_frame(path) -> np.ndarray:
    reader = imageio.get_reader(str(path))
    try:
        return reader.get_data(0)
    finally:
        reader.close()


def test_recorder_on_simulate(tmp_path, arm, plant):
    dt, duration, fps = 1e-3, 0.2, 30
    rec = VideoRecorder(tmp_path / "sub" / "dir" / "arm.mp4", dt, fps=fps, width=W, height=H)
    assert rec.every == round(1 / (fps * dt)) == 33
    simulate(plant, _HoldTorque(arm.nv), np.array([-math.pi, 0, 0, 0]), np.zeros(4), duration, dt, on_step=rec)
    steps = int(round(duration / dt))
    expected = len(range(0, steps, rec.every))  # k = 0, 33, ..., 198
    assert rec.frames == expected == 7
    path = rec.close()
    assert path.exists() and path.stat().st_size > 0
    assert path.suffix == (".mp4" if mp4_available() else ".gif")
    assert _count_frames(path) == expected
    frame = _first_frame(path)
    assert frame.shape[:2] == (H, W) and frame.std() > 5.0  # not blank
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary file left
    assert rec.close() == path  # idempotent


@pytest.mark.skipif(not mp4_available(), reason="no H.264 encoder (imageio-ffmpeg with libx264) here")
def test_mp4_is_h264(tmp_path, plant):
    rec = VideoRecorder(tmp_path / "a.mp4", 0.01, fps=50, width=W, height=H)
    for k in range(5):
        rec(k, plant)
    path = rec.close()
    reader = imageio.get_reader(str(path))
    meta = reader.get_meta_data()
    reader.close()
    assert meta["codec"] == "h264" and meta["size"] == (W, H)
    assert meta["fps"] == pytest.approx(50, rel=1e-3)  # every = 2 steps of 10 ms: real time


def test_gif_and_odd_size(tmp_path, plant):
    rec = VideoRecorder(tmp_path / "a.gif", 0.02, fps=25, width=W + 1, height=H + 1)
    assert rec.every == 2
    for k in range(6):  # a GIF merges identical consecutive frames: move the arm
        plant.reset(np.array([0.3 * k, 0.0, 0.0, 0.0]), np.zeros(4))
        rec(k, plant)
    assert rec.frames == 3
    path = rec.close()
    assert path.suffix == ".gif" and _count_frames(path) == 3


def test_replay_synthetic_log(tmp_path, arm, plant):
    dt = 1e-3
    t = np.arange(0.0, 0.5, dt)
    n = t.size
    q = np.zeros((n, 4))
    q[:, 0] = -math.pi + 2.0 * t
    q[:, 3] = np.sin(8 * t)
    z = np.zeros((n, 4))
    log = Log(t=t, q=q, v=z, u=z, u_applied=z, optimality_error=np.zeros(n), update_time=np.zeros(n),
              meta={"experiment": "swingup", "robot": "arm4", "passive_dofs": [3]})
    log_path = log.save(tmp_path / "run.npz")
    path = render_log_video(log_path, path=tmp_path / "replay.mp4", fps=20, width=W, height=H)  # robot from meta
    assert _count_frames(path) == len(range(0, n, 50)) == 10
    path2 = render_log_video(log, arm, tmp_path / "crop.mp4", fps=20, width=W, height=H, plant=plant, t_end=0.2)
    assert _count_frames(path2) == len(range(0, 201, 50))


def test_errors(tmp_path, arm):
    with pytest.raises(ValueError):
        VideoRecorder(tmp_path / "x.mp4", 0.0)
    with pytest.raises(ValueError):
        VideoRecorder(tmp_path / "x.mp4", 1e-3, fps=-1)
    rec = VideoRecorder(tmp_path / "x.mp4", 1e-3)
    with pytest.raises(TypeError, match="cannot render"):
        rec(0, object())
    with pytest.raises(RuntimeError, match="no frame"):
        rec.close()
    assert not list(tmp_path.iterdir())
    with pytest.raises(ValueError, match="RGB uint8"):
        VideoRecorder(tmp_path / "y.mp4", 1e-3, width=4, height=4).add_frame(np.zeros((4, 4)))
