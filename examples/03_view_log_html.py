"""Turn a saved log into one self-contained HTML page with a 3-D animation (open it in any browser).

Run: python examples/03_view_log_html.py [LOG.npz] [OUT.html]
Without a log, runs a short swing-up (IDMPC_EXAMPLE_DURATION seconds, Pinocchio plant) and shows it.
The same from the command line: idmpc view LOG.npz --html OUT.html
"""

import os
import sys
from pathlib import Path

from idmpc.view import log_to_html

out = Path(sys.argv[2] if len(sys.argv) > 2 else "out/examples/swingup.html")
if len(sys.argv) > 1:
    log = Path(sys.argv[1])
else:
    from idmpc.experiments.swingup import SwingupSettings, run_swingup

    duration = float(os.environ.get("IDMPC_EXAMPLE_DURATION", "3.0"))
    summary = run_swingup(SwingupSettings(duration=duration, simulator="pinocchio"), out_dir=out.parent,
                          progress=False, plot=False)
    log = Path(summary["files"]["log"])

path = log_to_html(log, out, fps=30)
print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB): open it in a browser")
