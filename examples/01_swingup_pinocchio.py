"""Swing-up of the 4-link arm with a passive tip (Section 4.1) through the Python API.

C/GMRES on the inverse-dynamics formulation, the paper's settings, a Pinocchio plant.
Run: python examples/01_swingup_pinocchio.py   (IDMPC_EXAMPLE_DURATION=0.2 for a short run)
"""

import os

import numpy as np

from idmpc.closedloop import PinocchioPlant, simulate
from idmpc.formulation import InverseDynamicsFormulation
from idmpc.problem import Horizon, quadratic_problem
from idmpc.robot import planar_arm
from idmpc.solver import CGMRES, CGMRESSettings

duration = float(os.environ.get("IDMPC_EXAMPLE_DURATION", "2.0"))

robot = planar_arm(4, passive=[3])  # 0-based: the 4th (tip) joint is passive
# weights of Section 4.1: Qq = 1, Qv = 0.1, Qa = 0.005, R = 1e-4; N = 30, Tf = 1.5 s, alpha = 1
problem = quadratic_problem(robot, np.zeros(4), 1.0, 0.1, 0.005, 1e-4, Horizon(N=30, Tf=1.5, alpha=1.0))
controller = CGMRES(InverseDynamicsFormulation(problem), CGMRESSettings(kmax=5, sampling_period=1e-3))
q0, v0 = np.array([-np.pi, 0.0, 0.0, 0.0]), np.zeros(4)  # hanging at rest
log = simulate(PinocchioPlant(robot), controller, q0, v0, duration, 1e-3)

print(f"t = {log.t[-1] + 1e-3:.3f} s: q = {np.round(log.q[-1], 4)}, v = {np.round(log.v[-1], 4)}")
print(f"mean update time {1e3 * np.mean(log.update_time):.2f} ms, final |F| = {log.optimality_error[-1]:.2e}")
