"""The swing-up in MuJoCo, recorded to an MP4 (or a GIF without an H.264 encoder) while it runs.

Run: python examples/02_swingup_mujoco_video.py [OUT.mp4]   (IDMPC_EXAMPLE_DURATION=0.2 for a short run)
Needs offscreen rendering: MUJOCO_GL=egl (the default set by idmpc) on a headless machine.
"""

import os
import sys

from idmpc.closedloop import simulate
from idmpc.closedloop.mujoco_plant import MujocoPlant
from idmpc.closedloop.video import VideoRecorder
from idmpc.experiments.swingup import SwingupSettings, build

duration = float(os.environ.get("IDMPC_EXAMPLE_DURATION", "6.0"))
out = sys.argv[1] if len(sys.argv) > 1 else "out/examples/swingup_mujoco.mp4"

settings = SwingupSettings(duration=duration)  # the paper's settings of Section 4.1
robot, problem, controller = build(settings)
plant = MujocoPlant(robot)
with VideoRecorder(out, settings.sampling_period, fps=30, width=640, height=480) as video:
    log = simulate(plant, controller, *settings.initial_state(), settings.duration, settings.sampling_period,
                   on_step=video)
plant.close()
print(f"{video.frames} frames written to {video.path}; final q = {log.q[-1].round(3)}")
