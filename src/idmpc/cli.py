"""The ``idmpc`` command line.

Exit codes: 0 success, 1 the controller failed (diverged, fell, missed its
goal), 2 bad usage.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import logging
import sys

from . import __version__
from .argtypes import HelpFormatter as _Formatter
from .argtypes import int_list as _int_list
from .argtypes import nonnegative_float as _nonnegative_float
from .argtypes import output_dir as _output_dir
from .argtypes import output_file as _output_file
from .argtypes import positive_float as _positive_float
from .argtypes import positive_int as _positive_int

log = logging.getLogger("idmpc")

#: modules that add a subcommand through ``add_parser(subparsers)`` and run it through ``run(args)``
SUBCOMMAND_MODULES = ("idmpc.experiments.bench", "idmpc.experiments.anymal", "idmpc.experiments.report",
                      "idmpc.view", "idmpc.experiments.sweep", "idmpc.experiments.arm",
                      "idmpc.experiments.gait")


def _add_swingup(sub):
    from .experiments.swingup import (
        CONTROLLERS,
        FORMULATIONS,
        SIMULATORS,
        SwingupSettings,
    )
    d = SwingupSettings()
    p = sub.add_parser("swingup", formatter_class=_Formatter,
                       help="experiment 4.1: swing-up of the n-link arm with a passive joint",
                       description="Swing the n-link arm up from hanging at rest with C/GMRES on the inverse-dynamics "
                                   "formulation (Section 4.1). Writes the log (.npz), a figure like Fig. 2 (.png) and a "
                                   "JSON summary. Defaults are the paper's settings.")
    p.add_argument("--simulator", choices=SIMULATORS, default=d.simulator, help="the plant")
    p.add_argument("--formulation", choices=FORMULATIONS, default=d.formulation,
                   help="inverse dynamics (the paper's) or forward dynamics (Appendix B)")
    p.add_argument("--controller", choices=CONTROLLERS, default=d.controller,
                   help="C/GMRES, the Ipopt baseline, or the Gauss-Newton/Riccati real-time iteration on the ID "
                        "formulation (fixed-base robots; not yet real-time)")
    p.add_argument("--duration", type=_positive_float, default=d.duration, help="simulated time [s]")
    p.add_argument("--links", type=_positive_int, default=d.links, help="number of links")
    p.add_argument("--passive", type=_int_list, default=None,
                   help="passive joints, comma-separated 1-based indices (default: the tip); '' for none")
    p.add_argument("--N", type=_positive_int, default=d.N, help="horizon discretisation steps")
    p.add_argument("--kmax", type=_positive_int, default=d.kmax, help="GMRES iterations per update")
    p.add_argument("--Tf", type=_positive_float, default=d.Tf, help="final horizon length [s]")
    p.add_argument("--alpha", type=_positive_float, default=d.alpha, help="horizon growth rate of (37)")
    p.add_argument("--sampling-period", type=_positive_float, default=d.sampling_period, help="[s]")
    p.add_argument("--Qa", type=_nonnegative_float, default=d.Qa, help="acceleration weight")
    p.add_argument("--delay-compensation", action="store_true", help="predict the state by (34) before (33)")
    p.add_argument("--disturbance-estimate", action="store_true",
                   help="offset-free control: a momentum observer estimates a constant generalized disturbance "
                        "(model error) that the controller's model takes, u = ID - d (ID formulation, C/GMRES or "
                        "newton)")
    p.add_argument("--disturbance-time-constant", type=_positive_float, default=d.disturbance_time_constant,
                   help="time constant of the disturbance estimate [s]")
    p.add_argument("--video", type=_output_file, default=None, metavar="PATH",
                   help="also write an MP4 of the run (GIF where no encoder is available), rendered offscreen by "
                        "MuJoCo from the log")
    p.add_argument("--out", type=_output_dir, default="out/swingup", help="output directory")
    p.add_argument("--json", type=_output_file, default=None, help="JSON summary path (default: in --out)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    from .experiments.disturbance_options import add_disturbance_arguments
    add_disturbance_arguments(p)
    from .experiments.limit_options import add_swingup_limit_arguments
    add_swingup_limit_arguments(p)
    p.set_defaults(func=_run_swingup)


def _run_swingup(args) -> int:
    from .experiments.disturbance_options import disturbances_from_args
    from .experiments.swingup import SwingupSettings, check_limits, make_robot, run_swingup
    passive = (args.links,) if args.passive is None else tuple(args.passive)
    try:
        settings = SwingupSettings(links=args.links, passive=passive, N=args.N, kmax=args.kmax, Tf=args.Tf,
                                   alpha=args.alpha, sampling_period=args.sampling_period, duration=args.duration,
                                   Qa=args.Qa, simulator=args.simulator, formulation=args.formulation,
                                   controller=args.controller, delay_compensation=args.delay_compensation,
                                   disturbance_estimate=args.disturbance_estimate,
                                   disturbance_time_constant=args.disturbance_time_constant,
                                   torque_limit=args.torque_limit, joint_limits=args.joint_limits)
        disturbances = disturbances_from_args(args)
        if disturbances is not None:
            disturbances.check(make_robot(settings))
        check_limits(settings)
    except ValueError as e:
        log.error("bad settings: %s", e)
        return 2
    try:
        summary = run_swingup(settings, out_dir=args.out, json_path=args.json, progress=not args.no_progress,
                              disturbances=disturbances)
    except NotImplementedError as e:  # the controller cannot take the problem (C/GMRES and inequalities)
        log.error("bad settings: %s", e)
        return 2
    if args.video:
        from .closedloop.log import Log
        from .closedloop.video import render_log_video
        from .experiments.common import write_json
        written = render_log_video(Log.load(summary["files"]["log"]), path=args.video)
        summary["files"]["video"] = str(written)
        write_json(summary["files"]["json"], summary)
    _report(summary, ["success", "failure", "final_config_error", "final_velocity", "max_abs_passive_torque_applied",
                      "max_abs_passive_torque_planned", "update_time_ms", "n_updates", "constraints", "files"])
    return 0 if summary["success"] else 1


def _report(summary: dict, keys) -> None:
    """The summary on stdout as JSON (machine-readable), the CLI's only output."""
    sys.stdout.write(json.dumps({k: summary.get(k) for k in keys}, indent=2) + "\n")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="idmpc", formatter_class=_Formatter,
                                     description="Nonlinear MPC of rigid-body robots on the inverse-dynamics "
                                                 "formulation (Katayama & Ohtsuka): experiments and benchmarks.")
    parser.add_argument("--version", action="version", version=f"idmpc {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    _add_swingup(sub)
    for name in SUBCOMMAND_MODULES:
        if importlib.util.find_spec(name) is not None:
            importlib.import_module(name).add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse: 0 for --help/--version, 2 for bad usage
        return int(e.code or 0)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    return int(args.func(args))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
