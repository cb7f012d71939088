"""A saved closed-loop log as ONE self-contained HTML file with a 3-D animation.

:func:`log_to_html` writes a page that needs no server and no network: the
MeshCat viewer (three.js inside, the JavaScript bundle that the ``meshcat``
Python package ships) is inlined, and so is the whole scene: the robot's
geometry and an animation of the logged motion, as the msgpack commands a
MeshCat server would have sent. The commands are produced by Pinocchio's own
:class:`pinocchio.visualize.MeshcatVisualizer`, driven with a recording
"window" in place of the ZeroMQ connection to a MeshCat server: its
``loadViewerModel`` gives the objects, one ``display(q)`` per video frame
gives the placements, which become the keyframes of a MeshCat animation.

Geometry: Pinocchio geometry models of simple primitives built from the
kinematic tree (:func:`primitive_geometry`): for the planar arm, a box per link
(the paper's 0.1 m wide links; a white sphere on a passive joint, black on an
actuated one, as in Fig. 1); for a floating-base robot such as ANYmal, a box
for the base, capsules for the legs and spheres for the feet (the URDF's meshes
would make a 40 MB page, and the MeshCat bundle fails to animate them).

In the browser: drag to orbit, scroll to zoom; the animation loops, with play,
pause and a time scrubber in the "Animations" panel.

The robot is found from ``log.meta`` (see :func:`robot_from_log`) or given.
The command line: ``idmpc view LOG --html PATH [--fps N]``.
"""

from __future__ import annotations

import argparse
import base64
import html
import json
import logging
import os
import warnings
from pathlib import Path

import numpy as np
import pinocchio as pin

from .argtypes import output_file as _output_file
from .closedloop.log import robot_from_log

logger = logging.getLogger(__name__)

__all__ = ["log_to_html", "robot_from_log", "primitive_geometry", "scene_commands", "add_parser", "run",
           "viewer_js_path"]

_ORANGE = np.array([0.85, 0.45, 0.1, 1.0])
_BLUE = np.array([0.25, 0.45, 0.8, 1.0])
_GREY = np.array([0.55, 0.55, 0.58, 1.0])
_BLACK = np.array([0.12, 0.12, 0.12, 1.0])
_WHITE = np.array([0.95, 0.95, 0.95, 1.0])


# ---------------------------------------------------------------------- geometry
def _chain_points(model: pin.Model, joint: int) -> list[list[np.ndarray]]:
    """Polylines (in the joint frame) from the joint to each child joint, or through its frames to the farthest."""
    children = [model.jointPlacements[c].translation.copy() for c in range(1, model.njoints)
                if model.parents[c] == joint]
    if children:
        return [[np.zeros(3), c] for c in children]
    frames = [i for i, f in enumerate(model.frames) if f.parentJoint == joint and f.type != pin.FrameType.JOINT]
    if not frames:
        return []
    far = max(frames, key=lambda i: np.linalg.norm(model.frames[i].placement.translation))
    if np.linalg.norm(model.frames[far].placement.translation) < 1e-9:
        return []
    points = []
    i = far
    while i > 0 and model.frames[i].parentJoint == joint and model.frames[i].type != pin.FrameType.JOINT:
        p = model.frames[i].placement.translation.copy()
        if not points or np.linalg.norm(points[-1] - p) > 1e-9:
            points.append(p)
        i = model.frames[i].parentFrame
    if np.linalg.norm(points[-1]) > 1e-9:
        points.append(np.zeros(3))
    return [points[::-1]] if len(points) > 1 else []


def _segment_placement(a: np.ndarray, b: np.ndarray) -> tuple[pin.SE3, float]:
    d = b - a
    length = float(np.linalg.norm(d))
    R = pin.Quaternion.FromTwoVectors(np.array([0.0, 0.0, 1.0]), d / length).toRotationMatrix()
    return pin.SE3(R, 0.5 * (a + b)), length


def primitive_geometry(robot) -> pin.GeometryModel:
    """A visual Pinocchio geometry model of primitives (boxes, capsules, spheres) for any robot.

    Fixed-base robots (the arm): each link a box, ``0.1 x 0.1`` m in section
    for 1 m links, from its joint to the next joint (or its farthest frame,
    the tip), coloured alternately orange and blue as in the MuJoCo plant's
    video, with a sphere at each joint, white if passive, black if actuated.
    Floating-base robots: the base a box spanning its child joints, each
    other link capsules along its frames, spheres at joints and leaf ends.
    """
    import coal

    model = robot.model
    gm = pin.GeometryModel()
    passive_joints = set(int(j) for j in robot.passive_joints)
    floating = bool(getattr(robot, "floating_base", False))
    lengths = [float(np.linalg.norm(b - a)) for j in range(1, model.njoints)
               for line in _chain_points(model, j) for a, b in zip(line[:-1], line[1:])]
    scale = float(np.median(lengths)) if lengths else 0.3
    width = min(0.1, max(0.02, 0.1 * scale))

    def add(name, joint, placement, geometry, color):
        obj = pin.GeometryObject(name, joint, placement, geometry)
        obj.meshColor = np.asarray(color, dtype=float)
        gm.addGeometryObject(obj)

    for j in range(1, model.njoints):
        name = model.names[j]
        lines = _chain_points(model, j)
        if floating and j == 1:
            pts = np.array([p for line in lines for p in line[1:]] or [np.zeros(3)])
            lo, hi = pts.min(axis=0), pts.max(axis=0)
            half = np.maximum(0.5 * (hi - lo) + 0.5 * width, 2.0 * width)
            half[2] = max(half[2], 3.0 * width)
            add(f"{name}_base", j, pin.SE3(np.eye(3), 0.5 * (lo + hi)), coal.Box(*(2.0 * half)), _GREY)
            continue
        color = (_ORANGE, _BLUE)[(j - 1) % 2] if not floating else (_ORANGE if j % 3 != 1 else _GREY)
        joint_color = _WHITE if j in passive_joints else _BLACK
        add(f"{name}_joint", j, pin.SE3.Identity(), coal.Sphere(0.75 * width if not floating else 1.2 * width),
            joint_color)
        for n, line in enumerate(lines):
            for s, (a, b) in enumerate(zip(line[:-1], line[1:])):
                if np.linalg.norm(b - a) < 1e-6:
                    continue
                placement, length = _segment_placement(a, b)
                geom = (coal.Box(width, width, length) if not floating
                        else coal.Capsule(0.8 * width, length))
                add(f"{name}_link{n}_{s}", j, placement, geom, color)
            if floating and not any(model.parents[c] == j for c in range(1, model.njoints)):
                add(f"{name}_end{n}", j, pin.SE3(np.eye(3), line[-1]), coal.Sphere(1.1 * width), _BLACK)
    return gm


# ---------------------------------------------------------------------- meshcat commands
class _RecordingWindow:
    """Stands in for meshcat's ZeroMQ window: keeps the commands instead of sending them.

    While :attr:`capture` is a dict, ``set_transform`` commands go there
    (path -> column-major 4x4) instead of the command list.
    """

    def __init__(self):
        self.commands: list[dict] = []
        self.capture: dict | None = None

    def send(self, command) -> None:
        data = command.lower()
        if self.capture is not None and data.get("type") == "set_transform":
            self.capture[data["path"]] = data["matrix"]
            return
        self.commands.append(data)


def _frame_rows(t: np.ndarray, fps: float) -> np.ndarray:
    """Log rows shown at ``t[0] + j / fps``: the last row at or before each frame time."""
    n = int(np.floor((t[-1] - t[0]) * fps + 1e-9)) + 1
    times = t[0] + np.arange(n) / fps
    return np.clip(np.searchsorted(t, times + 1e-12, side="right") - 1, 0, len(t) - 1)


def scene_commands(robot, qs: np.ndarray, fps: float = 30.0) -> list[dict]:
    """MeshCat commands (lowered, msgpack-ready) of the robot moving through the rows of ``qs`` at ``fps``.

    Objects and the first pose from Pinocchio's ``MeshcatVisualizer``, then the
    camera, then one animation with a keyframe per row.
    """
    import meshcat
    from meshcat.animation import AnimationClip
    from meshcat.path import Path as MPath
    from pinocchio.visualize import MeshcatVisualizer

    qs = np.atleast_2d(np.asarray(qs, dtype=float))
    gm = primitive_geometry(robot)
    window = _RecordingWindow()
    viz = MeshcatVisualizer(robot.model, None, gm)
    with warnings.catch_warnings(record=True) as caught:  # Pinocchio warns of geometries it cannot show
        warnings.simplefilter("always")
        viz.initViewer(viewer=meshcat.Visualizer(window=window))
        viz.loadViewerModel(rootNodeName=robot.name)
    for w in caught:
        logger.warning("MeshcatVisualizer: %s", w.message)
    viz.display(qs[0])
    window.commands.extend(_camera_commands(robot, qs[0]))
    clips: dict = {}
    for k, q in enumerate(qs):
        window.capture = {}
        viz.display(q)
        for path, matrix in window.capture.items():
            M = np.asarray(matrix, dtype=float).reshape(4, 4).T
            key = MPath(tuple(p for p in path.split("/") if p))
            clip = clips.setdefault(key, AnimationClip(fps=fps))
            xyzw = pin.Quaternion(M[:3, :3]).coeffs()
            clip.set_property(k, "position", "vector3", [float(x) for x in M[:3, 3]])
            clip.set_property(k, "quaternion", "quaternion", [float(x) for x in xyzw])
    window.capture = None
    if len(qs) > 1:
        window.commands.append({
            "type": "set_animation", "path": "",
            "animations": [{"path": p.lower(), "clip": c.lower()} for p, c in clips.items()],
            "options": {"play": True, "repetitions": float("inf")}})
    return window.commands


def _camera_commands(robot, q: np.ndarray) -> list[dict]:
    """Point the camera at the robot: a side view of a fixed-base arm, a 3/4 view of a floating base."""
    data = robot.create_data()
    pin.framesForwardKinematics(robot.model, data, q)
    points = np.array([data.oMf[i].translation for i in range(len(robot.model.frames))])
    root = data.oMi[1].translation
    commands: list[dict] = []
    if getattr(robot, "floating_base", False):
        target = np.array([root[0], root[1], 0.6 * root[2]])
        size = max(0.5, float(np.max(np.linalg.norm(points - root, axis=1))))
        offset = np.array([1.6, -2.2, 1.1]) * size  # world frame, z up
        # a solid floor just below the grid (the grid's lines alone vanish in some software WebGL renderers)
        import meshcat.geometry as mg
        floor = mg.Mesh(mg.Box([8.0, 8.0, 0.01]), mg.MeshLambertMaterial(color=0xB8BEC8))
        commands.append({"type": "set_object", "path": "/meshcat/floor", "object": floor.lower()})
        F = np.eye(4)
        F[:3, 3] = [root[0], root[1], -0.0075]
        commands.append({"type": "set_transform", "path": "/meshcat/floor", "matrix": [float(x) for x in F.T.flatten()]})
    else:
        target = root.copy()
        model = robot.model
        size = max(0.5, sum(float(np.linalg.norm(b - a)) for j in range(1, model.njoints)
                            for line in _chain_points(model, j) for a, b in zip(line[:-1], line[1:])))
        offset = np.array([0.0, -1.75 * size, 0.15 * size])
        commands.append({"type": "set_property", "path": "/Grid", "property": "visible", "value": False})
    T = np.eye(4)
    T[:3, 3] = target
    return commands + [
        {"type": "set_transform", "path": "/Cameras/default", "matrix": [float(x) for x in T.T.flatten()]},
        {"type": "set_property", "path": "/Cameras/default/rotated/<object>", "property": "position",
         # three.js camera frame: y up: (x, y, z)_three = (x, z, -y)_world
         "value": [float(offset[0]), float(offset[2]), float(-offset[1])]}]


def viewer_js_path() -> Path:
    """The MeshCat viewer bundle (``main.min.js``, three.js included) of the meshcat package."""
    import meshcat
    path = Path(meshcat.__file__).parent / "viewer" / "dist" / "main.min.js"
    if not path.is_file():
        raise FileNotFoundError(f"meshcat's viewer bundle is missing: {path}")
    return path


# ---------------------------------------------------------------------- HTML
_PAGE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="generator" content="idmpc view">
<title>{title}</title>
<style>
  body {{ margin: 0; font-family: sans-serif; }}
  #meshcat-pane {{ width: 100vw; height: 100vh; overflow: hidden; }}
  #idmpc-info {{ position: absolute; left: 8px; bottom: 8px; padding: 6px 10px; background: rgba(255,255,255,0.8);
                 border-radius: 4px; font-size: 13px; line-height: 1.4; max-width: 60vw; }}
  #idmpc-time {{ font-weight: bold; font-variant-numeric: tabular-nums; }}
  #idmpc-status.error {{ color: #b00; font-weight: bold; }}
</style>
</head>
<body>
<div id="meshcat-pane"></div>
<div id="idmpc-info"><div><b>{title}</b></div><div>{subtitle}</div>
<div>t = <span id="idmpc-time">{t0}</span> s &nbsp; <span id="idmpc-status">loading&hellip;</span></div>
<noscript>This page needs JavaScript (and WebGL) to show the animation.</noscript></div>
<script>
{viewer_js}
</script>
<script>
(function () {{
  var status = document.getElementById("idmpc-status");
  try {{
    var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
    window.idmpcViewer = viewer;
    var commands = {commands};
    for (var i = 0; i < commands.length; i++) {{
      var bin = atob(commands[i]);
      var bytes = new Uint8Array(bin.length);
      for (var j = 0; j < bin.length; j++) bytes[j] = bin.charCodeAt(j);
      viewer.handle_command_bytearray(bytes);
    }}
    var t0 = {t0_js}, timeLabel = document.getElementById("idmpc-time");
    function tick() {{
      timeLabel.textContent = (t0 + (viewer.animator.time || 0)).toFixed(2);
      requestAnimationFrame(tick);
    }}
    tick();
    status.textContent = "{frames} frames at {fps} frames/s";
    document.body.setAttribute("data-idmpc-ready", "1");
  }} catch (e) {{
    status.textContent = "error: " + e;
    status.className = "error";
    document.body.setAttribute("data-idmpc-ready", "error");
  }}
}})();
</script>
</body>
</html>
"""


def log_to_html(log, html_path, robot=None, fps: float = 30, title: str | None = None) -> Path:
    """Write ``log`` (a :class:`~idmpc.closedloop.log.Log` or the path of one) as one self-contained HTML page.

    ``robot`` defaults to :func:`robot_from_log`; ``fps`` is the animation's
    frame rate (one keyframe per frame, taken from the log row at or before
    the frame's time); ``title`` heads the page. Rows
    after the first non-finite state (a diverged run) are dropped. The page is
    written to a temporary file then renamed, parent directories created.
    Returns the path written.
    """
    from .closedloop.log import Log

    source = None
    if not isinstance(log, Log):
        source = Path(log)
        log = Log.load(source)
    fps = float(fps)
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    if len(log) == 0:
        raise ValueError("the log is empty: nothing to show")
    if robot is None:
        robot = robot_from_log(log)
    q = np.asarray(log.q, dtype=float)
    t = np.asarray(log.t, dtype=float)
    if q.shape[1] != robot.nq:
        raise ValueError(f"the log has nq = {q.shape[1]}, robot {robot.name!r} has nq = {robot.nq}")
    finite = np.all(np.isfinite(q), axis=1) & np.isfinite(t)
    if not finite[0]:
        raise ValueError("the log's first state is not finite")
    if not finite.all():
        last = int(np.argmin(finite))
        logger.warning("log state not finite from t = %.4f s: the animation stops there", t[last])
        q, t = q[:last], t[:last]
    rows = _frame_rows(t, fps)
    commands = scene_commands(robot, q[rows], fps=fps)

    import umsgpack
    blobs = [base64.b64encode(umsgpack.packb(c)).decode("ascii") for c in commands]
    js = viewer_js_path().read_text(encoding="utf-8").replace("</script", "<\\/script")
    meta = log.meta or {}
    experiment = meta.get("experiment", "log")
    title = title or f"idmpc: {robot.name}, {experiment}"
    failure = meta.get("failure")
    subtitle = (f"{html.escape(source.name) + ', ' if source else ''}t = {t[0]:.3f} to {t[-1]:.3f} s, "
                f"{len(log)} logged states, nq = {robot.nq}"
                + (f"; <span style='color:#b00'>run failed: {html.escape(str(failure))}</span>" if failure else ""))
    page = _PAGE.format(title=html.escape(title), subtitle=subtitle, viewer_js=js, commands=json.dumps(blobs),
                        t0=f"{t[0]:.2f}", t0_js=repr(float(t[0])), frames=len(rows), fps=f"{fps:g}")
    out = Path(html_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(page, encoding="utf-8")
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    logger.info("wrote %s: %s, %d frames at %g frames/s, %.1f MB", out, robot.name, len(rows), fps,
                out.stat().st_size / 1e6)
    return out


# ---------------------------------------------------------------------- CLI
def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``idmpc view LOG --html PATH [--fps N] [--title TEXT]``."""
    p = subparsers.add_parser(
        "view", help="turn a saved log (.npz) into one self-contained HTML page with a 3-D animation",
        description="Write a single HTML file (no server, no network: the MeshCat/three.js viewer is inlined) "
                    "showing the robot of LOG moving as logged. Open it in any browser with WebGL.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("log", help="log file (.npz) written by a closed-loop run")
    p.add_argument("--html", type=_output_file, default=None, help="output HTML path (default: LOG with the suffix .html)")
    p.add_argument("--fps", type=float, default=30.0, help="animation frame rate")
    p.add_argument("--title", default=None, help="page title")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    """Run ``idmpc view``: 0 written, 2 bad input (missing log, unknown robot, bad fps)."""
    src = Path(args.log)
    if not src.is_file():
        logger.error("view: no such log file: %s", src)
        return 2
    if not (args.fps > 0 and np.isfinite(args.fps)):
        logger.error("view: --fps must be positive, got %s", args.fps)
        return 2
    out = Path(args.html) if args.html else src.with_suffix(".html")
    try:
        _output_file(str(out))
    except argparse.ArgumentTypeError as e:
        logger.error("view: --html: %s", e)
        return 2
    try:
        path = log_to_html(src, out, fps=args.fps, title=getattr(args, "title", None))
    except (ValueError, OSError, KeyError) as e:
        logger.error("view: %s", e)
        return 2
    logger.info("view: wrote %s", path)
    return 0
