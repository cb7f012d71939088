"""The closed loop: controller and plant, one sampling period at a time."""

from __future__ import annotations

import gc
import logging
import time as _time

import numpy as np

from ..solver import SolverDivergedError
from .disturbances import Disturbances, NoiseAndDelay, push_forces, push_frame
from .log import Log, LogRecorder
from .plant import Plant

log = logging.getLogger(__name__)


class ClosedLoopError(RuntimeError):
    """The controller failed during a closed-loop run; ``log`` holds the run so far."""

    def __init__(self, message: str, log: Log, cause: Exception | None = None):
        super().__init__(message)
        self.log = log
        self.cause = cause


def simulate(plant: Plant, controller, q0, v0, duration: float, sampling_period: float,
             t0: float = 0.0, progress: bool = False, meta: dict | None = None,
             on_step=None, disturbances: Disturbances | None = None) -> Log:
    """Run ``controller`` on ``plant`` from (q0, v0) for ``duration`` seconds.

    ``controller`` has ``init(t, q, v)``, ``update(t, q, v) -> u`` (nv torques) and,
    after each update, ``info.residual_norm`` (the optimality error); when
    ``info.components`` is a dict of block norms, each is logged as
    ``extra["residual_<name>"]``. The
    controller only sees the plant's measured state. With ``progress``, a tqdm
    bar shows simulated time. ``on_step(k, plant)`` is called after each step
    (for rendering videos).

    If the controller diverges, raises :class:`ClosedLoopError` carrying the
    log of the run so far (``error.log``): nothing computed is lost.

    ``disturbances`` (:class:`~idmpc.closedloop.disturbances.Disturbances`): the
    controller sees the noisy measurement, its torque reaches the plant ``delay``
    periods later, pushes act on the plant, and the plant's joint friction is set
    here; the log's ``q, v`` are then the plant's true states, ``extra["q_measured"]``
    and ``extra["v_measured"]`` what the controller saw (with noise),
    ``extra["push_force"]`` the total push force (with pushes), and
    ``meta["disturbances"]`` the settings and seed. A model mismatch is the plant's
    own: build the plant from ``disturbances.plant_robot(robot)`` (or apply
    ``disturbances.apply_to_mujoco(plant)``).

    During the loop the objects that existed before it are frozen out of Python's
    cyclic garbage collector (``gc.freeze``, undone at the end), so that its
    collections only scan what the loop allocates; a real-time loop of your own
    benefits from the same (``gc.collect(); gc.freeze()`` after the set-up).
    """
    if not (np.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be positive, got {duration}")
    if not (np.isfinite(sampling_period) and sampling_period > 0):
        raise ValueError(f"sampling period must be positive, got {sampling_period}")
    robot = plant.robot
    q0, v0 = robot.check_state(q0, v0, "initial state")
    n = int(round(duration / sampling_period))
    d = Disturbances() if disturbances is None else disturbances
    if not isinstance(d, Disturbances):
        raise TypeError(f"disturbances must be a Disturbances, got {type(d).__name__}")
    d.check(robot)
    signal = NoiseAndDelay(d, robot)
    extra = {"planned_passive_torque": (robot.n_passive,), "gmres_residual": ()}
    if signal.noisy:
        extra.update(q_measured=(robot.nq,), v_measured=(robot.nv,))
    if d.pushes:
        extra["push_force"] = (3,)
    push_frames = {p.frame: push_frame(robot, p.frame) for p in d.pushes}
    rec = LogRecorder(n, robot.nq, robot.nv, extra=extra)
    meta = dict(meta or {})
    d.configure_plant(plant)
    meta.setdefault("plant", plant.describe())
    if disturbances is not None:
        meta["disturbances"] = d.to_dict()
    plant.reset(q0, v0, t0)
    controller.init(t0, q0, v0)
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=n, unit="upd", desc=f"closed loop ({plant.name})", mininterval=0.5, leave=False)
    passive = robot.passive_dofs
    clock = _time.perf_counter
    # what exists now (models, Datas, the controller's buffers) lives through the run: moved out of the
    # cyclic garbage collector's generations, so that its collections during the loop only look at
    # what the loop allocates (a full collection over a process with Pinocchio, MuJoCo and numba
    # loaded otherwise lands on some updates); undone at the end. Not nested: an outer freeze stands.
    frozen = gc.get_freeze_count() == 0
    if frozen:
        gc.collect()
        gc.freeze()
    try:
        for k in range(n):
            t = t0 + k * sampling_period
            q, v = plant.state()
            qm, vm = signal.measure(q, v)
            start = clock()
            u = controller.update(t, qm, vm)
            elapsed = clock() - start
            if push_frames:
                by_frame: dict[int, np.ndarray] = {}
                for frame, force in push_forces(d.pushes, t, sampling_period).items():
                    by_frame[push_frames[frame]] = by_frame.get(push_frames[frame], 0.0) + force
                for fid in set(push_frames.values()):
                    plant.set_external_force(fid, by_frame.get(fid))
                rec.extra["push_force"][k] = sum(by_frame.values(), np.zeros(3))
            plant.step(signal.actuate(u), sampling_period)
            if signal.noisy:
                rec.extra["q_measured"][k] = qm
                rec.extra["v_measured"][k] = vm
            rec.t[k] = t
            rec.q[k] = q
            rec.v[k] = v
            rec.u[k] = u
            rec.u_applied[k] = plant.applied_tau
            rec.optimality_error[k] = controller.info.residual_norm
            rec.update_time[k] = elapsed
            rec.extra["planned_passive_torque"][k] = u[passive]
            rec.extra["gmres_residual"][k] = controller.info.gmres_residual
            comps = getattr(controller.info, "components", None)
            if comps:
                for name, value in comps.items():
                    key = f"residual_{name}"
                    if key not in rec.extra:
                        rec.extra[key] = np.full(n, np.nan)
                    rec.extra[key][k] = value
            rec.k = k + 1
            if on_step is not None:
                on_step(k, plant)
            if bar is not None:
                bar.update(1)
            if not (np.all(np.isfinite(q)) and np.all(np.isfinite(v))):
                raise SolverDivergedError(f"the plant state is not finite at t = {t:.4f} s", time=t, update=k)
    except SolverDivergedError as e:
        meta["failure"] = str(e)
        run = rec.to_log(meta)
        raise ClosedLoopError(str(e), run, e) from e
    finally:
        if frozen:
            gc.unfreeze()
        if bar is not None:
            bar.close()
    return rec.to_log(meta)
