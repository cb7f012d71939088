"""idmpc.view: a log as one self-contained HTML page, checked in a real (headless Chromium) browser."""

from __future__ import annotations

import math
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest

from idmpc.closedloop.log import Log

pytest.importorskip("meshcat", reason="the HTML viewer needs the meshcat package")

from idmpc.view import log_to_html, robot_from_log  # noqa: E402

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
# the link colours of the arm (orange, blue), shaded by the lights: the robot itself was drawn by WebGL
ORANGE = ((150, 256), (50, 150), (0, 80))
BLUE = ((20, 110), (50, 150), (120, 256))


def _arm_log(duration=1.0, dt=1e-3, links=4) -> Log:
    t = np.arange(0.0, duration, dt)
    n = t.size
    q = np.zeros((n, links))
    q[:, 0] = -math.pi + 1.5 * t
    q[:, 1] = 0.6 * np.sin(3 * t)
    q[:, -1] = 0.4 * np.sin(5 * t)
    z = np.zeros((n, links))
    return Log(t=t, q=q, v=z, u=z, u_applied=z, optimality_error=np.zeros(n), update_time=np.zeros(n),
               meta={"experiment": "swingup", "robot": f"arm{links}", "passive_dofs": [links - 1]})


def test_robot_from_log():
    robot = robot_from_log(_arm_log(0.01, links=3))
    assert robot.nq == 3 and list(robot.passive_dofs) == [2]
    log = _arm_log(0.01)
    log.meta = {"experiment": "swingup", "settings": {"passive": [2]}}
    assert list(robot_from_log(log).passive_dofs) == [1]
    log.meta = {}
    with pytest.raises(ValueError, match="pass the robot"):
        robot_from_log(log)


def test_html_is_self_contained(tmp_path):
    log_path = _arm_log().save(tmp_path / "arm.npz")
    out = log_to_html(log_path, tmp_path / "new" / "dir" / "arm.html", fps=20)
    text = out.read_text(encoding="utf-8")
    assert out.stat().st_size > 100_000  # the viewer bundle is inlined
    assert "MeshCat" in text and "handle_command_bytearray" in text
    assert not re.search(r"<script[^>]+src=", text) and "<link" not in text  # nothing to fetch
    assert "20 frames at 20 frames/s" in text
    assert [p.name for p in out.parent.iterdir()] == ["arm.html"]  # no temporary file left


def test_cli_view(tmp_path):
    from idmpc.view import add_parser, run
    import argparse

    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers())
    log_path = _arm_log(0.2).save(tmp_path / "arm.npz")
    args = parser.parse_args(["view", str(log_path), "--fps", "10"])
    assert run(args) == 0 and (tmp_path / "arm.html").is_file()
    assert run(parser.parse_args(["view", str(tmp_path / "missing.npz")])) == 2
    bad = Log.load(log_path)
    bad.meta = {}
    bad_path = bad.save(tmp_path / "bad.npz")
    assert run(parser.parse_args(["view", str(bad_path), "--html", str(tmp_path / "b.html")])) == 2


def test_cli_view_of_files_that_are_not_logs(tmp_path, capsys, caplog):
    from idmpc.cli import main

    truncated = _arm_log(0.2).save(tmp_path / "arm.npz")
    truncated.write_bytes(truncated.read_bytes()[:1000])
    assert main(["view", str(truncated)]) == 2
    err = capsys.readouterr().err + caplog.text
    assert f"{truncated} is not a log written by idmpc: not an .npz (zip) archive; truncated" in err
    assert "Traceback" not in err and "BadZipFile" not in err
    caplog.clear()
    pickled = tmp_path / "objects.npz"
    np.savez(pickled, a=np.array([{"a": 1}], dtype=object))
    assert main(["view", str(pickled)]) == 2
    err = capsys.readouterr().err + caplog.text
    assert f"{pickled} is not a log written by idmpc: it lacks the arrays 't', 'q'" in err
    assert "allow_pickle" not in err and "unsafe" not in err
    caplog.clear()
    assert main(["view", str(tmp_path / "missing.npz")]) == 2
    assert f"no such log file: {tmp_path / 'missing.npz'}" in capsys.readouterr().err + caplog.text
    assert not list(tmp_path.glob("*.html"))


def _count(image: np.ndarray, box) -> int:
    mask = np.ones(image.shape[:2], bool)
    for c, (lo, hi) in enumerate(box):
        mask &= (image[..., c] >= lo) & (image[..., c] < hi)
    return int(mask.sum())


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install -y chromium)")
def test_html_in_headless_chromium(tmp_path):
    from PIL import Image

    html_path = log_to_html(_arm_log(2.0), tmp_path / "arm.html")
    shot = tmp_path / "shot.png"
    profile = tmp_path / "profile"
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={profile}", "--window-size=800,600", "--virtual-time-budget=5000"]
    url = html_path.resolve().as_uri()
    proc = subprocess.run([CHROMIUM, *flags, f"--screenshot={shot}", url], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert shot.is_file(), proc.stderr[-2000:]
    image = np.asarray(Image.open(shot).convert("RGB"))
    assert image.shape == (600, 800, 3)
    assert image.std() > 10.0, "blank screenshot"
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 50, "too few colours: nothing was drawn"
    # the links themselves, drawn by WebGL (not only the page's text overlay)
    assert _count(image, ORANGE) > 100 and _count(image, BLUE) > 100, "the arm is not in the screenshot"
    # and the page's own script ran to the end
    dom = subprocess.run([CHROMIUM, *flags, "--dump-dom", url], capture_output=True, text=True, timeout=120)
    assert 'data-idmpc-ready="1"' in dom.stdout, dom.stdout[-500:] + dom.stderr[-1500:]


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-v"]))
