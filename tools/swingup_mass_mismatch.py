"""The swing-up on a Pinocchio plant whose link masses and inertias are scaled, with and without the
disturbance estimate: the final angle error of each run (the swing-up summary's final_config_error).

    PYTHONPATH=src:. python tools/swingup_mass_mismatch.py --controller newton --scale 1.1 --estimate

The plant's model is the tests' (tests/conftest.py: scaled_mass_robot).
"""

from __future__ import annotations

import argparse
import json
import time

from idmpc.closedloop import PinocchioPlant, simulate
from idmpc.closedloop.simulate import ClosedLoopError
from idmpc.experiments.swingup import SwingupSettings, build, loop_controller, summarize
from tests.conftest import scaled_mass_robot


def run(settings: SwingupSettings, scale: float) -> dict:
    robot, _problem, controller = build(settings)
    plant = PinocchioPlant(scaled_mass_robot(robot, scale))
    q0, v0 = settings.initial_state()
    failure = None
    start = time.perf_counter()
    try:
        log = simulate(plant, loop_controller(controller, robot, settings), q0, v0, settings.duration,
                       settings.sampling_period)
    except ClosedLoopError as e:
        log, failure = e.log, str(e)
    s = summarize(log, settings, robot, failure)
    return {"controller": settings.controller, "scale": scale, "estimate": settings.disturbance_estimate,
            "success": s["success"], "final_config_error": s["final_config_error"],
            "final_velocity": s["final_velocity"], "update_ms_median": s["update_time_ms"]["median"],
            "failure": failure, "wall_s": round(time.perf_counter() - start, 1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--controller", choices=("cgmres", "newton"), default="cgmres")
    p.add_argument("--scale", type=float, nargs="+", default=[1.1])
    p.add_argument("--estimate", action="store_true", help="with the disturbance estimate")
    p.add_argument("--time-constant", type=float, default=SwingupSettings.disturbance_time_constant)
    p.add_argument("--duration", type=float, default=10.0)
    a = p.parse_args()
    for scale in a.scale:
        settings = SwingupSettings(simulator="pinocchio", controller=a.controller, duration=a.duration,
                                   disturbance_estimate=a.estimate, disturbance_time_constant=a.time_constant)
        print(json.dumps(run(settings, scale)), flush=True)


if __name__ == "__main__":
    main()
