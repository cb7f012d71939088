"""Videos of closed-loop runs, rendered offscreen by MuJoCo.

:class:`VideoRecorder` is a ``simulate(..., on_step=...)`` callback: it renders
the plant every few steps and streams the frames to an encoder.
:func:`render_log_video` makes the same video after the fact from a saved
:class:`~idmpc.closedloop.log.Log`, by putting a MuJoCo plant in the logged
states one frame at a time (no dynamics is simulated).

Encoding: H.264 MP4 through ``imageio-ffmpeg``, whose wheel ships its own
ffmpeg binary. Where that package or its libx264 encoder is missing, the frames
go to an animated GIF (Pillow) instead and the path written has the suffix
``.gif``: :meth:`VideoRecorder.close` returns the real path (a GIF merges
identical consecutive frames into one longer frame, as Pillow writes it). Either way the file
appears atomically: frames go to a temporary file beside the target, renamed
over it on :meth:`~VideoRecorder.close`.

Frame rate: a frame is rendered every ``round(1 / (fps * sampling_period))``
steps (at least 1), from step 0 on, and the file's frame rate is the rate
actually sampled, ``1 / (every * sampling_period)``, so the video plays in real
time (30.3 frames/s for ``fps=30`` at 1 ms).
"""

from __future__ import annotations

import functools
import logging
import os
import subprocess
import time as _time
from pathlib import Path

import numpy as np

logger = logging.getLogger(__name__)

__all__ = ["VideoRecorder", "render_log_video", "mp4_available", "plant_for_robot"]


@functools.lru_cache(maxsize=1)
def _mp4_encoder() -> tuple[str | None, str]:
    """``(ffmpeg executable, "")`` if imageio-ffmpeg with libx264 is usable, else ``(None, reason)``."""
    try:
        import imageio_ffmpeg
    except ImportError as e:
        return None, f"imageio-ffmpeg is not installed ({e})"
    try:
        exe = imageio_ffmpeg.get_ffmpeg_exe()
    except Exception as e:  # RuntimeError when no binary is found
        return None, f"imageio-ffmpeg found no ffmpeg binary ({e})"
    try:
        out = subprocess.run([exe, "-hide_banner", "-encoders"], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError) as e:
        return None, f"cannot run {exe} ({e})"
    if " libx264 " not in out.stdout:
        return None, f"{exe} has no libx264 encoder"
    return exe, ""


def mp4_available() -> bool:
    """True if H.264 MP4 can be written here (imageio-ffmpeg with libx264)."""
    return _mp4_encoder()[0] is not None


class VideoRecorder:
    """Render a plant every few steps and write the frames to a video.

    Parameters
    ----------
    path:
        Target file; ``.mp4`` is written as H.264, or, where no encoder is
        available, a GIF with the same stem (see :meth:`close`). A path ending
        in ``.gif`` always gives a GIF. Parent directories are created.
    sampling_period:
        Seconds between two calls (the closed loop's sampling period).
    fps:
        Wanted frame rate; the real one is :attr:`fps_effective`.
    width, height, camera:
        Passed to ``plant.render``; odd sizes are padded by one black row or
        column for H.264 (which needs even sizes).
    quality:
        imageio-ffmpeg's quality, 0 to 10 (10 best).

    Use it as ``simulate(..., on_step=recorder)``, then ``recorder.close()``;
    or as a context manager, which closes it (and discards the frames if the
    block raised).
    """

    def __init__(self, path, sampling_period: float, fps: float = 30, width: int = 640, height: int = 480,
                 camera=None, quality: float = 7):
        sampling_period = float(sampling_period)
        fps = float(fps)
        if not (np.isfinite(sampling_period) and sampling_period > 0):
            raise ValueError(f"sampling_period must be positive, got {sampling_period}")
        if not (np.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be positive, got {fps}")
        self.width, self.height = int(width), int(height)
        if self.width < 1 or self.height < 1:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        self.requested_path = Path(path)
        self.sampling_period = sampling_period
        self.fps = fps
        self.every = max(1, int(round(1.0 / (fps * sampling_period))))
        self.fps_effective = 1.0 / (self.every * sampling_period)
        self.camera = camera
        self.quality = float(quality)
        exe, reason = _mp4_encoder()
        if self.requested_path.suffix.lower() == ".gif":
            self.format = "gif"
        elif exe is None:
            self.format = "gif"
            logger.warning("no H.264 encoder (%s): writing a GIF instead of %s", reason, self.requested_path)
        else:
            self.format = "mp4"
        suffix = ".mp4" if self.format == "mp4" else ".gif"
        self.path = self.requested_path.with_suffix(suffix)
        self._tmp = self.path.with_name(f".{self.path.stem}.{os.getpid()}.{id(self):x}.part{suffix}")
        self._writer = None  # imageio-ffmpeg generator
        self._gif_frames: list = []
        self._frames = 0
        self._closed = False
        self.render_seconds = 0.0
        self.encode_seconds = 0.0

    # ------------------------------------------------------------------ properties
    @property
    def frames(self) -> int:
        """Frames written so far."""
        return self._frames

    def due(self, k: int) -> bool:
        """True if step ``k`` is rendered."""
        return int(k) % self.every == 0

    # ------------------------------------------------------------------ recording
    def __call__(self, k: int, plant) -> None:
        """The ``on_step`` callback: render ``plant`` if step ``k`` is due."""
        if self._closed:
            raise RuntimeError(f"video {self.path} is already closed")
        if not self.due(k):
            return
        render = getattr(plant, "render", None)
        if render is None:
            raise TypeError(f"plant {type(plant).__name__} cannot render; use a MujocoPlant (or "
                            "render_log_video on the saved log)")
        start = _time.perf_counter()
        image = render(self.width, self.height, self.camera)
        self.render_seconds += _time.perf_counter() - start
        self.add_frame(image)

    def add_frame(self, image: np.ndarray) -> None:
        """Append one RGB ``uint8`` image of shape ``(height, width, 3)``."""
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"expected an RGB uint8 image, got {image.dtype} {image.shape}")
        if image.shape[:2] != (self.height, self.width):
            raise ValueError(f"expected a {self.width}x{self.height} image, got {image.shape[1]}x{image.shape[0]}")
        start = _time.perf_counter()
        if self.format == "mp4":
            self._write_mp4(image)
        else:
            from PIL import Image
            self._gif_frames.append(Image.fromarray(image).quantize(colors=256, method=Image.Quantize.MEDIANCUT))
        self.encode_seconds += _time.perf_counter() - start
        self._frames += 1

    def _write_mp4(self, image: np.ndarray) -> None:
        h, w = image.shape[:2]
        if h % 2 or w % 2:
            image = np.pad(image, ((0, h % 2), (0, w % 2), (0, 0)))
        if self._writer is None:
            import imageio_ffmpeg
            self._tmp.parent.mkdir(parents=True, exist_ok=True)
            self._writer = imageio_ffmpeg.write_frames(
                str(self._tmp), (image.shape[1], image.shape[0]), fps=self.fps_effective, codec="libx264",
                pix_fmt_in="rgb24", pix_fmt_out="yuv420p", quality=self.quality, macro_block_size=1,
                ffmpeg_log_level="error", output_params=["-movflags", "+faststart"])
            self._writer.send(None)
        self._writer.send(np.ascontiguousarray(image))

    # ------------------------------------------------------------------ output
    def close(self) -> Path:
        """Finish the file and move it into place; returns the path written.

        The suffix is ``.mp4`` or, without an H.264 encoder, ``.gif``. With no
        frame at all, raises ``RuntimeError`` (nothing is written).
        """
        if self._closed:
            return self.path
        self._closed = True
        if self._frames == 0:
            raise RuntimeError(f"no frame was recorded for {self.path}")
        start = _time.perf_counter()
        try:
            if self.format == "mp4":
                self._writer.close()
                self._writer = None
            else:
                self._tmp.parent.mkdir(parents=True, exist_ok=True)
                first, *rest = self._gif_frames
                first.save(self._tmp, format="GIF", save_all=True, append_images=rest,
                           duration=max(20, int(round(1000.0 / self.fps_effective))), loop=0)
                self._gif_frames = []
            os.replace(self._tmp, self.path)
        except BaseException:
            self._discard_tmp()
            raise
        self.encode_seconds += _time.perf_counter() - start
        logger.info("wrote %s video %s: %d frames at %.2f frames/s, %dx%d (render %.2f s, encode %.2f s)",
                    "H.264 MP4" if self.format == "mp4" else "GIF", self.path, self._frames, self.fps_effective,
                    self.width, self.height, self.render_seconds, self.encode_seconds)
        return self.path

    def abort(self) -> None:
        """Drop the frames and the temporary file; nothing is written."""
        self._closed = True
        if self._writer is not None:
            try:
                self._writer.close()
            except Exception:  # pragma: no cover - the file is discarded anyway
                logger.debug("closing the ffmpeg writer failed", exc_info=True)
            self._writer = None
        self._gif_frames = []
        self._discard_tmp()

    def _discard_tmp(self) -> None:
        try:
            self._tmp.unlink()
        except FileNotFoundError:
            pass

    def __enter__(self) -> VideoRecorder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def __del__(self):  # never leave a temporary file behind
        if not getattr(self, "_closed", True):
            try:
                self.abort()
            except Exception:  # pragma: no cover
                pass

    def describe(self) -> dict:
        """Settings and counters, for JSON summaries."""
        return {"path": str(self.path), "format": self.format, "frames": self._frames, "every": self.every,
                "fps": self.fps_effective, "width": self.width, "height": self.height,
                "render_seconds": self.render_seconds, "encode_seconds": self.encode_seconds}


def plant_for_robot(robot, **kwargs):
    """A MuJoCo plant showing ``robot``: ANYmal on its floor, any other robot by :class:`MujocoPlant`."""
    from .mujoco_plant import MujocoPlant
    if robot.name.startswith("anymal"):
        from .mujoco_anymal import anymal_plant
        return anymal_plant(robot, **kwargs)
    return MujocoPlant(robot, **kwargs)


def _log_sampling_period(t: np.ndarray) -> float:
    t = np.asarray(t, dtype=float)
    if t.size < 2:
        return 1e-3
    dt = float(np.median(np.diff(t)))
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError("the log's time stamps are not increasing")
    return dt


def render_log_video(log, robot=None, path="video.mp4", fps: float = 30, width: int = 640, height: int = 480,
                     camera=None, plant=None, t_start: float | None = None, t_end: float | None = None) -> Path:
    """Replay a saved log in a MuJoCo plant and render it; returns the path written.

    ``log`` is a :class:`~idmpc.closedloop.log.Log` or the path of one (.npz).
    ``robot`` defaults to the robot the log names (see :func:`idmpc.closedloop.log.robot_from_log`);
    ``plant`` to :func:`plant_for_robot`. Each rendered frame is a logged state
    put into the plant with ``reset`` (no dynamics). ``t_start``/``t_end`` crop
    the replay. Rows with a non-finite state (a diverged run) end the replay.
    """
    from .log import Log
    if not isinstance(log, Log):
        log = Log.load(log)
    if len(log) == 0:
        raise ValueError("the log is empty: nothing to render")
    if robot is None:
        from .log import robot_from_log
        robot = robot_from_log(log)
    if log.q.shape[1] != robot.nq or log.v.shape[1] != robot.nv:
        raise ValueError(f"log has nq={log.q.shape[1]}, nv={log.v.shape[1]}; robot {robot.name!r} has "
                         f"nq={robot.nq}, nv={robot.nv}")
    own_plant = plant is None
    if own_plant:
        plant = plant_for_robot(robot)
    dt = _log_sampling_period(log.t)
    rows = np.arange(len(log))
    if t_start is not None:
        rows = rows[log.t[rows] >= t_start - 1e-12]
    if t_end is not None:
        rows = rows[log.t[rows] <= t_end + 1e-12]
    if rows.size == 0:
        raise ValueError(f"no logged state between t_start={t_start} and t_end={t_end}")
    rec = VideoRecorder(path, dt, fps=fps, width=width, height=height, camera=camera)
    try:
        for k, row in enumerate(rows):
            if not rec.due(k):
                continue
            q, v = log.q[row], log.v[row]
            if not (np.all(np.isfinite(q)) and np.all(np.isfinite(v))):
                logger.warning("log state not finite at t = %.4f s: the video stops there", log.t[row])
                break
            plant.reset(q, v, float(log.t[row]))
            rec(k, plant)
        out = rec.close()
    except BaseException:
        rec.abort()
        raise
    finally:
        if own_plant:
            plant.close()
    return out
