"""The controllers' ``init`` compiles (or loads from numba's disk cache) every kernel their updates call:
the first update of a closed loop pays no compilation. Checked in a fresh interpreter, where nothing was
compiled before, by counting the compiled signatures of every numba function of idmpc."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = r'''
import json, sys
import numpy as np
from numba.core.registry import CPUDispatcher


def compiled():
    return {f"{name}.{attr}": len(obj.signatures) for name, mod in list(sys.modules.items())
            if name.startswith("idmpc") for attr, obj in list(vars(mod).items()) if isinstance(obj, CPUDispatcher)}


def check(controller, q, v, dt, updates=5):
    controller.init(0.0, q, v)
    before = compiled()
    for k in range(updates):
        controller.update(k * dt, q, v)
    after = compiled()
    return {"new": sorted(k for k in after if after[k] > before.get(k, 0)),
            "kernels": sum(1 for n in before.values() if n)}


def with_limits(problem, inequalities, dt):
    """Newton on the problem with inequality components (its interior-point method)."""
    from idmpc.problem import Problem
    from idmpc.solver.newton import NewtonRiccati, NewtonSettings
    p = Problem(problem.robot, problem.stage_cost, problem.terminal_cost, problem.horizon, contacts=problem.contacts,
                baumgarte=problem.baumgarte, inequalities=inequalities)
    return NewtonRiccati(p, NewtonSettings(sampling_period=dt))


def case(which, name):
    from idmpc.problem.inequalities import FrictionCone, JointVelocityLimits, TorqueLimits
    if which == "gait":  # the trot's controller through its first lift-off (the contact sets switch at 0.03 s)
        from idmpc.experiments.gait import GaitRunSettings, gait_controller
        from idmpc.robot.anymal import standing_configuration
        settings = GaitRunSettings()
        robot = settings.config.load()
        q0 = standing_configuration(robot=robot)
        return check(gait_controller(settings, robot, q0), q0, np.zeros(robot.nv), settings.sampling_period,
                     updates=20)
    limits = name == "newton-limits"
    name = "newton" if limits else name
    if which == "anymal":
        from idmpc.experiments import anymal as exp
        from idmpc.robot import anymal
        robot = anymal()
        q0 = exp.standing_configuration(robot=robot)
        settings = exp.AnymalSettings(N=5, kmax=3, controller=name)
        robot, problem, _formulation, controller, _refs = exp.build(settings, q0, robot)
        if limits:
            controller = with_limits(problem, [FrictionCone(0.5), TorqueLimits()], settings.sampling_period)
        return check(controller, q0, np.zeros(robot.nv), settings.sampling_period)
    from idmpc.experiments.swingup import SwingupSettings, build
    settings = SwingupSettings(controller=name, N=10)
    robot, problem, controller = build(settings)
    if limits:  # with terminal rows (the velocity limit)
        controller = with_limits(problem, [TorqueLimits(limit=5.0), JointVelocityLimits(limit=3.0)],
                                 settings.sampling_period)
    q0, v0 = settings.initial_state()
    return check(controller, q0 + 0.1, v0, settings.sampling_period)


print(json.dumps({name: case(sys.argv[1], name) for name in sys.argv[2:]}))
'''


def _run(*argv) -> dict:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).parents[2] / "src"),
                                                      os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, "-c", SCRIPT, *argv], capture_output=True, text=True, env=env,
                          timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _check(experiment: str) -> None:
    """In one fresh interpreter (the imports paid once), C/GMRES, Newton, then Newton with inequality rows."""
    for controller, out in _run(experiment, "cgmres", "newton", "newton-limits").items():
        assert out["kernels"] > 0  # the check sees the compiled kernels
        assert out["new"] == [], f"{experiment} {controller}: compiled in the updates, not in init: {out['new']}"


def test_swingup_updates_compile_nothing():
    _check("swingup")


@pytest.mark.slow
def test_anymal_updates_compile_nothing():
    _check("anymal")


@pytest.mark.slow
def test_gait_updates_compile_nothing():
    """The gait's first contact switch (the shift of the forces under new sets) compiles nothing either."""
    out = _run("gait", "newton")["newton"]
    assert out["kernels"] > 0
    assert out["new"] == [], f"gait: compiled in the updates, not in init: {out['new']}"
