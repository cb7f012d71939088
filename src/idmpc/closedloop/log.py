"""The log of a closed-loop run: one dataclass, saved as .npz. Plots only read logs."""

from __future__ import annotations

import json
import os
import re
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..utils.jsonio import json_default

#: the arrays every log has, one row per update
_ARRAYS = ("t", "q", "v", "u", "u_applied", "optimality_error", "update_time")


@dataclass
class Log:
    """Time histories of a closed-loop run, one row per controller update.

    ``q, v`` are the plant's states at ``t`` (what the controller saw, unless a
    disturbance adds measurement noise: see :func:`~idmpc.closedloop.simulate`); ``u`` the torque
    it commanded (nv, passive components included: the planned passive torque);
    ``u_applied`` the generalized torque the plant's actuators really produced
    (:attr:`Plant.applied_tau`: zero on passive joints, and saturated at the
    effort limits where the plant enforces them, so a command above a limit is
    logged at the limit);
    ``optimality_error`` |F| at each update; ``update_time`` the wall time of
    each update in seconds.
    """

    t: np.ndarray
    q: np.ndarray
    v: np.ndarray
    u: np.ndarray
    u_applied: np.ndarray
    optimality_error: np.ndarray
    update_time: np.ndarray
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.t)

    def save(self, path: str | Path) -> Path:
        """Write the log to ``path`` (.npz) atomically: a reader never sees half a file."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {k: getattr(self, k) for k in _ARRAYS}
        arrays.update({f"extra__{k}": np.asarray(v) for k, v in self.extra.items()})
        arrays["meta_json"] = np.array(json.dumps(self.meta, default=json_default))
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> Log:
        """Read a log written by :meth:`save`.

        Never unpickles. A file that is not such a log (truncated, another format,
        arrays missing, of the wrong shape or holding Python objects) raises
        ``ValueError`` naming the file and what is wrong; a missing or unreadable
        file raises ``OSError``.
        """
        path = Path(path)

        def bad(why: str) -> ValueError:
            return ValueError(f"{path} is not a log written by idmpc: {why}")

        with open(path, "rb") as fh:  # a missing or unreadable file: OSError naming it
            is_zip = zipfile.is_zipfile(fh)
        if not is_zip:
            raise bad("not an .npz (zip) archive; truncated, or another kind of file")
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = [k for k in _ARRAYS if k not in z.files]
                if missing:
                    raise bad(f"it lacks the array{'s' if len(missing) > 1 else ''} {', '.join(map(repr, missing))} "
                              f"(it has {', '.join(map(repr, z.files)) or 'no arrays'})")
                arrays = {}
                for k in z.files:
                    try:
                        arrays[k] = z[k]
                    except ValueError as e:  # numpy refuses object arrays without allow_pickle
                        why = ("holds Python objects (not loaded: that would unpickle it)" if "allow_pickle" in str(e)
                               else f"cannot be read ({e})")
                        raise bad(f"array {k!r} {why}") from None
        except (zipfile.BadZipFile, zlib.error, EOFError) as e:
            raise bad(f"the archive is damaged ({e})") from None
        n = len(arrays["t"]) if arrays["t"].ndim == 1 else None  # the rows
        for k in _ARRAYS:
            a = arrays[k]
            if not np.issubdtype(a.dtype, np.number):
                raise bad(f"array {k!r} has dtype {a.dtype}, not numbers")
            ndim = 2 if k in ("q", "v", "u", "u_applied") else 1
            if a.ndim != ndim or len(a) != n:
                raise bad(f"array {k!r} has shape {a.shape}, expected "
                          + ("(n,)" if ndim == 1 else "(n, dimension)") + f" with n = {n} the length of 't'")
        meta = {}
        if "meta_json" in arrays:
            try:
                meta = json.loads(str(arrays["meta_json"]))
            except json.JSONDecodeError as e:
                raise bad(f"its metadata is not JSON ({e})") from None
        extra = {k[len("extra__"):]: a for k, a in arrays.items() if k.startswith("extra__")}
        return cls(**{k: arrays[k] for k in _ARRAYS}, extra=extra, meta=meta)


class LogRecorder:
    """Preallocated rows, filled one update at a time; ``to_log`` keeps the rows written."""

    def __init__(self, n: int, nq: int, nv: int, extra: dict[str, tuple] | None = None):
        self.k = 0
        self.t = np.full(n, np.nan)
        self.q = np.full((n, nq), np.nan)
        self.v = np.full((n, nv), np.nan)
        self.u = np.full((n, nv), np.nan)
        self.u_applied = np.full((n, nv), np.nan)
        self.optimality_error = np.full(n, np.nan)
        self.update_time = np.full(n, np.nan)
        self.extra = {k: np.full((n,) + tuple(shape), np.nan) for k, shape in (extra or {}).items()}

    def to_log(self, meta: dict | None = None) -> Log:
        k = self.k
        return Log(t=self.t[:k].copy(), q=self.q[:k].copy(), v=self.v[:k].copy(), u=self.u[:k].copy(),
                   u_applied=self.u_applied[:k].copy(), optimality_error=self.optimality_error[:k].copy(),
                   update_time=self.update_time[:k].copy(), extra={n: a[:k].copy() for n, a in self.extra.items()},
                   meta=dict(meta or {}))


def robot_from_log(log):
    """The idmpc robot a log was made with, from ``log.meta``.

    * ``meta["experiment"] == "swingup"`` (or ``meta["robot"]`` like ``"arm4"``):
      the planar arm with ``log.q.shape[1]`` links, passive joints from
      ``meta["passive_dofs"]`` (else ``meta["settings"]["passive"]``, 1-based,
      else the tip);
    * ``"anymal"`` (experiment or robot name): ANYmal B.

    Raises ``ValueError`` when the log says neither: pass the robot explicitly.
    """
    meta = getattr(log, "meta", None) or {}
    experiment = str(meta.get("experiment", "")).lower()
    name = str(meta.get("robot", "")).lower()
    nq = int(np.asarray(log.q).shape[1])
    if experiment == "anymal" or name.startswith("anymal"):
        from ..robot import anymal
        robot = anymal()
        if robot.nq != nq:
            raise ValueError(f"the log has nq = {nq}, ANYmal has {robot.nq}")
        return robot
    if experiment in ("swingup", "bench") or re.fullmatch(r"arm\d*", name):
        from ..robot import planar_arm
        if "passive_dofs" in meta:
            passive = [int(i) for i in meta["passive_dofs"]]
        elif isinstance(meta.get("settings"), dict) and "passive" in meta["settings"]:
            passive = [int(j) - 1 for j in meta["settings"]["passive"]]
        else:
            passive = [nq - 1]
        return planar_arm(nq, passive=passive)
    raise ValueError(f"cannot tell the robot of this log (meta experiment={meta.get('experiment')!r}, "
                     f"robot={meta.get('robot')!r}); pass the robot explicitly")
