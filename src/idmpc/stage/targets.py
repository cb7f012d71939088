"""The contact targets of the contact constraint (10): where each contact must stay."""

from __future__ import annotations

import numpy as np
import pinocchio as pin


class ContactTargets:
    """Each contact's target position p_ref (and, for a surface contact, orientation R_ref).

    A contact's target is the user's (``contact.target``: a position, or an SE3 for a
    surface contact), else the contact frame's world placement at the configuration
    given to :meth:`fix` (the solvers fix them at their first state). ``p_ref``
    (n_contacts, 3) and ``R_ref`` (n_surface, 3, 3) or None are None until fixed.
    """

    def __init__(self, robot, contacts):
        self.robot, self.contacts = robot, list(contacts)
        self._data = robot.create_data()
        self.p_ref: np.ndarray | None = None
        self.R_ref: np.ndarray | None = None

    @property
    def fixed(self) -> bool:
        return self.p_ref is not None

    def placements(self, q) -> list:
        """World placements of the contact frames at configuration ``q``."""
        pin.forwardKinematics(self.robot.model, self._data, np.asarray(q, dtype=float))
        return [self._data.oMi[c.joint_id] * c.placement for c in self.contacts]

    def fix(self, q=None) -> None:
        """Fix the targets: the user's, else the contact frames' placements at ``q``."""
        placements = None
        if any(c.target is None for c in self.contacts):
            if q is None:
                raise ValueError("some contacts have no target: give the configuration q to measure them at")
            placements = self.placements(q)
        p, R = [], []
        for k, c in enumerate(self.contacts):
            if c.target is None:
                M = placements[k]
                p.append(M.translation.copy())
                if c.dim == 6:
                    R.append(M.rotation.copy())
            elif c.dim == 3:
                p.append(np.asarray(c.target, dtype=float))
            else:
                p.append(c.target.translation.copy())
                R.append(c.target.rotation.copy())
        self.p_ref = np.array(p).reshape(len(self.contacts), 3)
        self.R_ref = np.array(R) if R else None

    def reset(self) -> None:
        """Forget the targets."""
        self.p_ref = self.R_ref = None

    def error(self, q) -> np.ndarray:
        """The contact constraint psi(q) (10) at a configuration, stacked per contact (world-aligned):
        the position error, and for a surface contact the orientation error vex(skew(R R_refᵀ))."""
        if not self.fixed:
            raise ValueError("the contact targets are not fixed yet")
        out, s = [], 0
        for k, (c, M) in enumerate(zip(self.contacts, self.placements(q))):
            out.append(M.translation - self.p_ref[k])
            if c.dim == 6:
                E = M.rotation @ self.R_ref[s].T
                out.append(0.5 * np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]]))
                s += 1
        return np.concatenate(out) if out else np.zeros(0)
