"""The paper's planar n-link arm (Section 4.1, Fig. 1)."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import pinocchio as pin

from .robot import Robot


def planar_arm(n_links: int = 4, passive: Iterable[int | str] = (), length: float = 1.0,
               width: float = 0.1, mass: float = 1.0) -> Robot:
    """Build the n-link arm of Section 4.1.

    Links are uniform boxes ``length x width x width`` of ``mass`` kg; the joints are
    massless revolute joints about parallel y axes, so the arm moves in the vertical
    x-z plane under gravity (-z). Joint angle zero is the upright arm; every link
    starts at its joint and extends along its local +z.

    ``passive`` takes joint names (``"joint1"`` ... ``"jointN"``) or 0-based indices.
    """
    if isinstance(n_links, bool) or not isinstance(n_links, (int, np.integer)) or n_links < 1:
        raise ValueError(f"n_links must be an integer >= 1, got {n_links!r}")
    for name, value in (("length", length), ("width", width), ("mass", mass)):
        if not np.isfinite(value) or value <= 0:
            raise ValueError(f"{name} must be positive, got {value}")
    model = pin.Model()
    model.name = f"arm{n_links}"
    # Inertia of a uniform box about its centre, the long side along z.
    inertia = np.diag([mass * (length**2 + width**2) / 12.0,
                       mass * (length**2 + width**2) / 12.0,
                       mass * (2.0 * width**2) / 12.0])
    parent = 0
    parent_frame = 0
    for i in range(n_links):
        placement = pin.SE3(np.eye(3), np.array([0.0, 0.0, length if i > 0 else 0.0]))
        jid = model.addJoint(parent, pin.JointModelRY(), placement, f"joint{i + 1}")
        model.appendBodyToJoint(jid, pin.Inertia(mass, np.array([0.0, 0.0, length / 2.0]), inertia),
                                pin.SE3.Identity())
        jframe = model.addJointFrame(jid, parent_frame)
        parent_frame = model.addBodyFrame(f"link{i + 1}", jid, pin.SE3.Identity(), jframe)
        parent = jid
    model.addFrame(pin.Frame("tip", parent, parent_frame,
                             pin.SE3(np.eye(3), np.array([0.0, 0.0, length])), pin.FrameType.OP_FRAME))
    return Robot(model, passive=passive, name=f"arm{n_links}")
