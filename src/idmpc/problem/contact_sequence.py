"""Contact sequences: phases in absolute time, each with its active contacts and their footholds.

A :class:`ContactSequence` is problem data: which of the problem's contacts (the candidates, by name)
are active over each phase [start, end) of absolute time, and where each stance contact's point is held
(its foothold, the target p_ref of psi (10) in Baumgarte's row (20)). A controller samples it at the
stage times of each horizon (:meth:`ContactSequence.sets_at`) and passes the result to
``NewtonRiccati.set_contact_sets`` and ``set_contact_targets``, so that a switch falls anywhere in the
horizon and moves through it as time goes on.

Conventions of :meth:`~ContactSequence.sets_at`:

* phases are half-open, [start, end): a stage whose time is exactly a switch time takes the phase that
  starts there (the stage starting at the switch already has the new set);
* before the first phase the first phase holds, after the last one the last phase holds;
* a contact inactive at a time gets the foothold of its next stance (else its previous one, else the
  origin) as its target: the solver replaces that contact's rows by f_c = 0, so the value is not used,
  but it is finite and the target does not jump when the contact becomes active.

A contact in stance over several consecutive phases (a walk's foot stays down while the others step)
has one foothold over that stance: :meth:`~ContactSequence.set_foothold` moves the whole stance.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["ContactSequence", "Phase"]


@njit(cache=True)
def _phase_indices(starts, t, out):  # pragma: no cover - compiled
    """out[k]: the last phase whose start is <= t[k] (0 before the first), as ``np.searchsorted(starts, t,
    'right') - 1`` clipped to the phases; False (out partly written) when a time is not finite."""
    K = starts.shape[0]
    for k in range(t.shape[0]):
        tk = t[k]
        if not math.isfinite(tk):
            return False
        lo, hi = 0, K  # the first start > tk, by bisection
        while lo < hi:
            mid = (lo + hi) // 2
            if starts[mid] <= tk:
                lo = mid + 1
            else:
                hi = mid
        out[k] = min(max(lo - 1, 0), K - 1)
    return True


@njit(cache=True)
def _filled_footholds(footholds, mask, run_lo, run_hi, out):  # pragma: no cover - compiled
    """out = the footholds (phases, n_contacts, 3) with an inactive contact's replaced by its next stance's
    foothold if that is known (finite), else by its previous stance's if known, else left (NaN)."""
    K, nc = mask.shape
    for k in range(K):
        for c in range(nc):
            src = k
            if not mask[k, c]:
                kn, kp = run_hi[k, c] + 1, run_lo[k, c] - 1
                if kn < K and math.isfinite(footholds[kn, c, 0]) and math.isfinite(footholds[kn, c, 1]) \
                        and math.isfinite(footholds[kn, c, 2]):
                    src = kn
                elif kp >= 0 and math.isfinite(footholds[kp, c, 0]) and math.isfinite(footholds[kp, c, 1]) \
                        and math.isfinite(footholds[kp, c, 2]):
                    src = kp
            for r in range(3):
                out[k, c, r] = footholds[src, c, r]


class Phase:
    """One phase: [start, end) in absolute time [s], its active contacts (names) and their footholds
    ({name: (3,)}; a stance contact without one gets it from the neighbouring phase of the same stance,
    or must be set before it is sampled)."""

    __slots__ = ("start", "end", "active", "footholds")

    def __init__(self, start: float, end: float, active, footholds: dict | None = None):
        self.start, self.end = start, end
        if isinstance(active, str):
            raise TypeError(f"a phase's active contacts are a sequence of names, got the string {active!r}")
        self.active = tuple(active)
        self.footholds = dict(footholds or {})

    def __repr__(self) -> str:
        return f"Phase({self.start:g}, {self.end:g}, {list(self.active)})"


class ContactSequence:
    """Phases (sorted, non-overlapping, contiguous or with gaps) over the contacts named ``contacts``.

    Raises ``ValueError`` naming the problem for: no contacts, duplicate contact names, no phase, a start
    or end that is not a finite number, a phase with end <= start, unsorted or overlapping phases, an
    unknown contact name, a foothold of an inactive contact or one that is not a finite 3-vector.
    A gap between phases is allowed: a time in the gap takes the phase that ends before it (the
    previous phase holds until the next begins).
    """

    def __init__(self, contacts, phases):
        names = tuple(getattr(c, "name", c) for c in contacts)
        if not names:
            raise ValueError("a contact sequence needs at least one contact")
        if any(not isinstance(n, str) for n in names):
            raise TypeError("contacts are named by strings (or objects with a .name)")
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate contact names in {names}")
        self.contacts = names
        self.nc = len(names)
        phases = list(phases)
        if not phases:
            raise ValueError("a contact sequence needs at least one phase")
        for k, ph in enumerate(phases):
            if not isinstance(ph, Phase):
                raise TypeError(f"phase {k} is a {type(ph).__name__}, not a Phase")
            for what in ("start", "end"):
                x = getattr(ph, what)
                if isinstance(x, bool) or not isinstance(x, (int, float, np.floating, np.integer)) \
                        or not math.isfinite(x):
                    raise ValueError(f"phase {k}: {what} must be a finite number, got {x!r}")
            if not ph.end > ph.start:
                raise ValueError(f"phase {k}: end {ph.end:g} is not after start {ph.start:g}")
            for name in ph.active:
                if name not in names:
                    raise ValueError(f"phase {k}: unknown contact {name!r} (the contacts: "
                                     f"{', '.join(map(repr, names))})")
            for name in ph.footholds:
                if name not in ph.active:
                    raise ValueError(f"phase {k}: a foothold for {name!r}, which is not active in the phase")
        for k in range(1, len(phases)):
            a, b = phases[k - 1], phases[k]
            if b.start < a.start:
                raise ValueError(f"phases are not sorted by start time: phase {k} starts at {b.start:g}, "
                                 f"before phase {k - 1} ({a.start:g})")
            if b.start < a.end:
                raise ValueError(f"phases {k - 1} and {k} overlap: [{a.start:g}, {a.end:g}) and "
                                 f"[{b.start:g}, {b.end:g})")
        K = len(phases)
        self.phases = phases
        self.starts = np.array([float(p.start) for p in phases])
        self.ends = np.array([float(p.end) for p in phases])
        self.mask = np.zeros((K, self.nc), dtype=bool)
        for k, ph in enumerate(phases):
            self.mask[k, [names.index(n) for n in ph.active]] = True
        # per phase and contact, the first and last phase of the run (stance or swing) containing it
        self.run_lo = np.zeros((K, self.nc), dtype=np.int64)
        self.run_hi = np.zeros((K, self.nc), dtype=np.int64)
        for c in range(self.nc):
            for k in range(K):
                self.run_lo[k, c] = self.run_lo[k - 1, c] if k and self.mask[k - 1, c] == self.mask[k, c] else k
            for k in range(K - 1, -1, -1):
                self.run_hi[k, c] = (self.run_hi[k + 1, c] if k < K - 1 and self.mask[k + 1, c] == self.mask[k, c]
                                     else k)
        self.footholds = np.full((K, self.nc, 3), np.nan)
        for k, ph in enumerate(phases):
            for name, p in ph.footholds.items():
                self._store(k, names.index(name), p)
        # a foothold given in one phase of a stance holds over the whole stance
        for c in range(self.nc):
            for run in self.stances(c):
                given = [k for k in run if np.isfinite(self.footholds[k, c]).all()]
                if given:
                    first = self.footholds[given[0], c].copy()
                    for k in given[1:]:
                        if not np.allclose(self.footholds[k, c], first):
                            raise ValueError(f"contact {self.contacts[c]!r}: phases {given[0]} and {k} of one "
                                             "stance give different footholds")
                    self.footholds[run, c] = first
        self._filled_cache = None

    # ------------------------------------------------------------------ queries
    def _store(self, k: int, c: int, p) -> None:
        a = np.asarray(p, dtype=float)
        if a.shape != (3,) or not np.isfinite(a).all():
            raise ValueError(f"phase {k}: the foothold of {self.contacts[c]!r} must be a finite 3-vector, got {p!r}")
        self.footholds[k, c] = a

    def stances(self, c: int) -> list[list[int]]:
        """Contact c's stances: runs of consecutive phase indices in which it is active."""
        runs, cur = [], []
        for k in range(len(self.phases)):
            if self.mask[k, c]:
                cur.append(k)
            elif cur:
                runs.append(cur)
                cur = []
        if cur:
            runs.append(cur)
        return runs

    def index(self, name: str) -> int:
        """The column of contact ``name``; ``ValueError`` naming it if unknown."""
        if name not in self.contacts:
            raise ValueError(f"unknown contact {name!r} (the contacts: {', '.join(map(repr, self.contacts))})")
        return self.contacts.index(name)

    def phase_index(self, times) -> np.ndarray:
        """The phase of each time (K,): the last phase whose start is <= t (the first before the first
        phase), so that [start, end) phases hold and a gap or the end keeps the previous phase."""
        t = np.atleast_1d(np.asarray(times, dtype=float))
        out = np.empty(t.shape, dtype=np.int64)
        if not _phase_indices(self.starts, np.ascontiguousarray(t).reshape(-1), out.reshape(-1)):
            raise ValueError("times contain NaN or inf")
        return out

    def set_foothold(self, name: str, time: float, p) -> None:
        """The foothold of contact ``name`` over its stance containing ``time`` (the whole stance);
        ``ValueError`` if the contact is not in stance then."""
        c = self.index(name)
        k = int(self.phase_index(time)[0])
        if not self.mask[k, c]:
            raise ValueError(f"contact {name!r} is not in stance at t = {time:g}")
        run = slice(self.run_lo[k, c], self.run_hi[k, c] + 1)
        a = np.asarray(p, dtype=float)
        if a.shape != (3,) or not np.isfinite(a).all():
            raise ValueError(f"the foothold of {name!r} must be a finite 3-vector, got {p!r}")
        self.write_footholds(run, c, a)

    def write_footholds(self, phases, contacts, P) -> None:
        """Set the footholds of the (phase, contact) entries ``phases``, ``contacts`` (index arrays, or a run of
        phases and one contact) to ``P`` (3-vectors, broadcast as numpy does), unchecked: a planner's writes,
        many per update (:meth:`set_foothold` checks one stance's)."""
        self.footholds[phases, contacts] = P
        self._filled_cache = None

    def stance_bounds(self, name: str, time: float) -> tuple[float, float]:
        """(start, end) of contact ``name``'s stance or swing containing ``time`` (the run of consecutive
        phases with the same activity of that contact)."""
        c = self.index(name)
        k = int(self.phase_index(time)[0])
        return float(self.starts[self.run_lo[k, c]]), float(self.ends[self.run_hi[k, c]])

    def active_at(self, times) -> np.ndarray:
        """(K, n_contacts) bool: the active contacts at the times (the conventions of the module docstring)."""
        return self.mask[self.phase_index(times)]

    def sets_at(self, times) -> tuple[np.ndarray, np.ndarray]:
        """(active (K, n_contacts) bool, targets (K, n_contacts, 3)) at the times (K,), with the
        conventions of the module docstring. A stance contact without a foothold raises ``ValueError``."""
        idx = self.phase_index(times)
        active = self.mask[idx]
        P = self.filled_footholds()
        targets = P[idx]
        finite = np.isfinite(targets)
        if finite.all():
            return active, targets
        missing = active & ~finite.all(axis=2)
        if missing.any():
            i, c = np.argwhere(missing)[0]
            raise ValueError(f"contact {self.contacts[c]!r} is in stance at t = {np.atleast_1d(times)[i]:g} "
                             "without a foothold")
        return active, np.nan_to_num(targets, nan=0.0)

    def filled_footholds(self) -> np.ndarray:
        """The footholds (phases, n_contacts, 3), an inactive contact's the next stance's foothold (else the
        previous one's; NaN if neither is known); kept until a foothold changes (not to be written)."""
        if self._filled_cache is not None:
            return self._filled_cache
        P = np.empty_like(self.footholds)
        _filled_footholds(self.footholds, self.mask, self.run_lo, self.run_hi, P)
        self._filled_cache = P
        return P
