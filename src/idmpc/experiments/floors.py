"""The floors the benchmarks measure the solvers against: the Pinocchio calls an update needs.

C/GMRES's floor is (kmax + 3) x N x the stage's Pinocchio call (:func:`stage_call`); a Newton
iteration's floor is every Pinocchio call the iteration needs, the linearisation
(:meth:`NewtonFloor.stage`, N stages) and each line-search trial point
(:meth:`NewtonFloor.line_search`). :class:`FloorSampler` times them during a closed-loop run,
between updates, so that machine drift hits the updates and the floor alike.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ..stage import horizon_model, zero_fext
from ..utils.timing import median_call_time


class FloorSampler:
    """Time one stage's Pinocchio call during a closed-loop run (the floor of the benchmarks).

    Used as (part of) ``simulate``'s ``on_step`` callback: every ``every`` steps it
    times ``repeats`` calls of ``call`` and keeps the per-call median of each
    sample, so machine drift hits the updates and the floor alike.
    """

    def __init__(self, call, every: int = 500, repeats: int = 200, stages: int = 1, measure=None):
        import time as _t
        self._clock = _t.perf_counter
        self.call, self.every, self.repeats = call, every, repeats
        #: stages evaluated by one call (a horizon model of K copies): the floor is per stage
        self.stages = int(stages)
        #: instead of timing ``call``: a function returning one sample (s per stage) itself
        self.measure = measure
        self.samples: list[float] = []

    def sample(self) -> None:
        if self.measure is not None:
            self.samples.append(float(self.measure()))
            return
        clock, call = self._clock, self.call
        times = np.empty(self.repeats)
        for i in range(self.repeats):
            s = clock()
            call()
            times[i] = clock() - s
        self.samples.append(float(np.median(times)) / self.stages)

    def __call__(self, k: int, plant=None) -> None:
        if k % self.every == 0:
            self.sample()

    @property
    def seconds(self) -> float:
        if not self.samples:
            self.sample()
        return float(np.median(self.samples))


def stage_call(robot, formulation: str, stages: int = 1):
    """The Pinocchio call of one stage evaluation: RNEA derivatives (ID) or ABA derivatives (FD).

    ``stages`` = K > 1: the call the chunked ID stage loop makes, computeRNEADerivatives on a
    horizon model of K copies (time it, then divide by K: :class:`FloorSampler` ``stages``).
    """
    m = robot.model
    if stages > 1 and formulation != "fd":
        m = horizon_model(m, stages)
    d = m.createData()
    rng = np.random.default_rng(0)
    q = pin.randomConfiguration(m, -np.ones(m.nq), np.ones(m.nq)) if not robot.is_vector_space else rng.standard_normal(m.nq)
    v, a = rng.standard_normal(m.nv), rng.standard_normal(m.nv)
    if formulation == "fd":
        return lambda: pin.computeABADerivatives(m, d, q, v, a)
    return lambda: pin.computeRNEADerivatives(m, d, q, v, a)


def stages_per_call(controller) -> int:
    """How many stages one computeRNEADerivatives call of the controller's stage loop evaluates (1 for FD,
    Ipopt and single calls; K for a chunked horizon model; N for the stacked one)."""
    formulation = getattr(controller, "formulation", None)
    if formulation is not None and hasattr(formulation, "dyn") and hasattr(formulation, "_fused"):
        return id_stage_calls(formulation)[1]
    stages = getattr(controller, "stages", None)
    dyn = getattr(stages, "dyn", None)
    if dyn is not None:
        backend = getattr(dyn, "backend", "per_stage")
        return int(dyn.N) if backend == "stacked" else int(getattr(dyn, "chunk", 1))
    return 1


def id_stage_calls(formulation) -> tuple[str, int]:
    """(backend, K): how the ID residual calls computeRNEADerivatives, K stages per call.

    The fused vector-space path (fused stage path of the formulation), when the formulation
    uses it, is set up by its first fast residual (C/GMRES's ``init``)."""
    fused = formulation.__dict__.get("_fused_id")
    if fused:
        return f"fused (K = {fused.chunk})", int(fused.chunk)
    dyn = formulation.dyn
    backend = getattr(dyn, "backend", "per_stage")
    if backend == "stacked":
        return backend, int(formulation.N)
    return backend, int(getattr(dyn, "chunk", 1))


class NewtonFloor:
    """The per-stage Pinocchio calls of one :class:`~idmpc.solver.newton.NewtonRiccati` iteration, timed.

    :meth:`stage`: the calls one stage of the linearisation makes; :meth:`line_search`: those of
    one stage of one line-search trial point. Both at a given (q, v, a, f), in seconds per stage.
    The horizon models the calls run on are built once.
    """

    def __init__(self, solver):
        self.solver = solver
        self.robot, self.model, self.N = solver.robot, solver.model, solver.N
        self.lie, self.nf = solver.lie, solver.nf
        problem = solver.problem
        self.configuration_terms = ([tm for tm in problem.stage_cost if tm.variable == "q"] if self.lie else [])
        self.lin = solver.stages.lin if self.nf else None
        self._data = self.robot.create_data()
        self._models: dict = {}
        self._placement_data = self.lin.big.createData() if self.lin is not None else None

    def _horizon(self, copies: int) -> pin.Model:
        """The horizon model of ``copies`` copies, for ``integrate`` and ``difference`` only: those take no
        Data, and a Data of a horizon model is large (Pinocchio sizes some of its members as nv^3)."""
        if copies not in self._models:
            self._models[copies] = horizon_model(self.model, copies)
        return self._models[copies]

    def _fext(self, f):
        """On each contact joint the force f[:3] (ones without f), else zero."""
        fext = zero_fext(self.model)
        f3 = np.asarray(f, dtype=float)[:3] if f is not None else np.ones(3)
        for c in self.solver.problem.contacts:
            fext[c.joint_id] = pin.Force(np.r_[f3, np.zeros(3)])
        return fext

    def placements(self, q, repeats: int = 200) -> float:
        """One K-th of ``forwardKinematics`` on the compiled contact path's horizon model of K copies (the
        placements of K stages); 0 without that path (no contacts, or the numpy fallback)."""
        lin = self.lin
        if lin is None:
            return 0.0
        Qb, bd = np.tile(q, lin.K), self._placement_data
        return median_call_time(lambda: pin.forwardKinematics(lin.big, bd, Qb), repeats) / lin.K

    def stage(self, q, v, a, f=None, repeats: int = 200) -> float:
        """Seconds of the Pinocchio calls one stage of the linearisation makes, at (q, v, a, f).

        With contacts ``computeRNEADerivatives`` with fext and the stage's share of the placements
        (:meth:`placements`; ``forwardKinematics`` per stage on the numpy fallback path), else
        ``computeRNEADerivatives``; on a Lie group ``dIntegrate`` and ``dDifference`` of the
        dynamics (32), one N-th of the ``integrate`` and ``difference`` that the linearisation makes
        for all stages at once on the horizon model of N copies, and, per configuration cost term,
        ``tangentMap`` or ``dDifference``. The compiled algebra is what the floor leaves out.
        """
        m, d = self.model, self._data
        q, v, a = (np.asarray(x, dtype=float) for x in (q, v, a))
        fext = self._fext(f)
        dv = 0.01 * v
        q1 = pin.integrate(m, q, dv)
        ref = pin.neutral(m)
        lie = self.lie
        coords = [tm.mode == "coordinates" for tm in self.configuration_terms]
        contacts = bool(self.nf)
        lin = self.lin

        def stage():
            if contacts:
                if lin is None:
                    pin.forwardKinematics(m, d, q)
                pin.computeRNEADerivatives(m, d, q, v, a, fext)
            else:
                pin.computeRNEADerivatives(m, d, q, v, a)
            if lie:
                pin.dIntegrate(m, q, dv)
                pin.dDifference(m, q1, q, pin.ARG1)
                for coordinates in coords:
                    if coordinates:
                        pin.tangentMap(m, q)
                    else:
                        pin.dDifference(m, ref, q, pin.ARG1)

        t = median_call_time(stage, repeats) + self.placements(q, repeats)
        if lie:
            N = self.N
            big = self._horizon(N)
            Qb, dVb, Q1b = np.tile(q, N), np.tile(dv, N), np.tile(q1, N)
            t += median_call_time(lambda: pin.difference(big, Q1b, pin.integrate(big, Qb, dVb)), repeats) / N
        return t

    def line_search(self, q, v, a, f=None, repeats: int = 200) -> float:
        """Seconds per stage of the Pinocchio calls of one line-search trial point at (q, v, a, f).

        With contacts ``rnea`` with fext and the placements (as in :meth:`stage`), else the share
        of one stage of ``rnea`` on the horizon model of the values' chunk; on a Lie group one N-th
        of the retraction's ``integrate`` and of the defects' ``integrate`` and ``difference`` on
        the horizon model.
        """
        m, d = self.model, self._data
        q, v, a = (np.asarray(x, dtype=float) for x in (q, v, a))
        N = self.N
        if self.nf:
            fext = self._fext(f)
            if self.lin is None:
                def stage():
                    pin.forwardKinematics(m, d, q)
                    pin.rnea(m, d, q, v, a, fext)
            else:
                def stage():
                    pin.rnea(m, d, q, v, a, fext)
            t = median_call_time(stage, repeats) + self.placements(q, repeats)
        else:
            st = self.solver.stages
            s0, e0, big, bd = st.values_pieces[0]  # the largest piece
            K = e0 - s0
            Qb, Vb, Ab = np.tile(q, K), np.tile(v, K), np.tile(a, K)
            t = median_call_time(lambda: pin.rnea(big, bd, Qb, Vb, Ab), repeats) / K
        if self.lie:
            big, big1 = self._horizon(N), self._horizon(N + 1)
            dv = 0.01 * v
            Qb, dVb, Q1, dV1 = np.tile(q, N), np.tile(dv, N), np.tile(q, N + 1), np.tile(dv, N + 1)

            def horizon():
                pin.integrate(big1, Q1, dV1)
                pin.difference(big, Qb, pin.integrate(big, Qb, dVb))

            t += median_call_time(horizon, repeats) / N
        return t


def task_floor(solver, q, repeats: int = 40) -> tuple[float, float]:
    """Seconds of the task terms' Pinocchio calls in one Newton update at configuration q on every stage:
    (the linearisation's ``computeJointJacobians`` on the stage horizon and the terminal stage, one
    line-search trial's ``forwardKinematics`` on the same); (0, 0) without batched task terms."""
    out = [0.0, 0.0]
    for tasks, K in ((solver._tasks, solver.N), (solver._tasks_T, 1)):
        if tasks is None or tasks.horizon_kinematics is None:
            continue
        Q = np.tile(q, (K, 1))
        hk = tasks.horizon_kinematics
        out[0] += median_call_time(lambda: hk.pinocchio_call(Q, True), repeats)
        out[1] += median_call_time(lambda: hk.pinocchio_call(Q, False), repeats)
    return out[0], out[1]


def newton_update_floor(solver, q, v, a, f=None, trials: float = 1.0, iterations: int = 1,
                        stage_s: float | None = None) -> dict:
    """The floor of one Newton update: ``iterations`` x (N t(stage) + the task terms' linearisation)
    + ``trials`` (the mean line-search trial points per update) x (N t(line-search stage) + the task terms'
    trial), at (q, v, a, f) on every stage (:class:`NewtonFloor`, :func:`task_floor`). ``stage_s``: t(stage)
    sampled during a run, instead of timing it here. Returns ``floor_ms`` and its parts [s]: ``stage_s``,
    ``line_search_s`` (per stage), ``task_s``, ``task_trial_s`` (per update)."""
    fl = NewtonFloor(solver)
    stage = fl.stage(q, v, a, f) if stage_s is None else stage_s
    ls = fl.line_search(q, v, a, f)
    task_lin, task_trial = task_floor(solver, q)
    floor_ms = 1e3 * (iterations * (solver.N * stage + task_lin) + trials * (solver.N * ls + task_trial))
    return {"floor_ms": floor_ms, "stage_s": stage, "line_search_s": ls, "task_s": task_lin,
            "task_trial_s": task_trial}
