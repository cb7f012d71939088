"""The example scripts run headless to the end (short runs: IDMPC_EXAMPLE_DURATION)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _run(script: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, IDMPC_EXAMPLE_DURATION="0.2", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"),
               MPLBACKEND="Agg")
    env.pop("DISPLAY", None)
    return subprocess.run([sys.executable, str(EXAMPLES / script), *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)


def _check(proc: subprocess.CompletedProcess) -> None:
    assert proc.returncode == 0, f"exit {proc.returncode}\nstdout:\n{proc.stdout[-2000:]}\nstderr:\n{proc.stderr[-4000:]}"


def test_01_swingup_pinocchio(tmp_path):
    proc = _run("01_swingup_pinocchio.py", cwd=tmp_path)
    _check(proc)
    assert "t = 0.200 s" in proc.stdout


def test_02_swingup_mujoco_video(tmp_path):
    proc = _run("02_swingup_mujoco_video.py", str(tmp_path / "v.mp4"), cwd=tmp_path)
    if proc.returncode != 0 and "gl" in proc.stderr.lower() and "context" in proc.stderr.lower():
        pytest.skip(f"offscreen rendering unavailable: {proc.stderr[-300:]}")
    _check(proc)
    written = list(tmp_path.glob("v.*"))
    assert len(written) == 1 and written[0].stat().st_size > 0 and "7 frames" in proc.stdout


def test_03_view_log_html(tmp_path):
    pytest.importorskip("meshcat")
    proc = _run("03_view_log_html.py", cwd=tmp_path)
    _check(proc)
    html = tmp_path / "out" / "examples" / "swingup.html"
    assert html.is_file() and "MeshCat" in html.read_text()
