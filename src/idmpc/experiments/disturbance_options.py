"""The disturbance options shared by the experiment commands (``idmpc swingup``, ``idmpc anymal``)."""

from __future__ import annotations

import argparse
import math

from ..argtypes import nonnegative_int as _nonnegative_int
from ..closedloop.disturbances import Disturbances, Push

DESCRIPTION = (
    "Measurement noise (Gaussian, seeded; q perturbed through pin.integrate), a delay between measurement and "
    "torque, a plant whose masses differ from the controller's model, joint friction in the plant, pushes. "
    "All are off by default; the settings and the seed go into the log's metadata and the JSON summary.")


def _numbers(text: str) -> float | tuple[float, ...]:
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or comma-separated numbers, got {text!r}") from None
    if not values or any(not math.isfinite(x) or x < 0 for x in values):
        raise argparse.ArgumentTypeError(f"expected numbers >= 0, got {text!r}")
    return values[0] if len(values) == 1 else tuple(values)


def _named_number(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    try:
        x = float(value)
    except ValueError:
        x = float("nan")
    if not sep or not name.strip() or not math.isfinite(x) or x < 0:
        raise argparse.ArgumentTypeError(f"expected NAME=NUMBER (a number >= 0), got {text!r}")
    return name.strip(), x


def _push(text: str) -> Push:
    parts = [p.strip() for p in text.split(",")]
    try:
        numbers = [float(p) for p in parts[:5]]
        if len(parts) not in (5, 6):
            raise ValueError
        return Push(numbers[0], numbers[1], tuple(numbers[2:5]), parts[5] if len(parts) == 6 else None)
    except ValueError as e:
        detail = f": {e}" if str(e) else ""
        raise argparse.ArgumentTypeError(f"expected TIME,DURATION,FX,FY,FZ[,FRAME], got {text!r}{detail}") from None


def add_disturbance_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the disturbance options (an argument group) to an experiment's parser."""
    g = parser.add_argument_group("disturbances", DESCRIPTION)
    g.add_argument("--noise-q", type=_numbers, default=0.0, metavar="SIGMA[,...]",
                   help="std of the configuration noise [rad or m], one number or one per degree of freedom (nv)")
    g.add_argument("--noise-v", type=_numbers, default=0.0, metavar="SIGMA[,...]",
                   help="std of the velocity noise [rad/s or m/s], one number or one per degree of freedom")
    g.add_argument("--delay", type=_nonnegative_int, default=0, metavar="K",
                   help="sampling periods between a measurement and the torque computed from it reaching the plant")
    g.add_argument("--mass-scale", type=float, default=1.0, metavar="S",
                   help="the plant's link masses and inertias times S (the controller keeps the nominal model)")
    g.add_argument("--link-mass-scale", type=_named_number, action="append", default=[], metavar="LINK=S",
                   help="one link's mass and inertia times S in the plant (a joint or frame name; repeatable)")
    g.add_argument("--payload", type=_named_number, action="append", default=[], metavar="FRAME=KG",
                   help="a point mass at a frame's origin in the plant (repeatable)")
    g.add_argument("--damping", type=_numbers, default=0.0, metavar="D[,...]",
                   help="viscous joint damping in the plant [N m s/rad], one number (every joint) or nv")
    g.add_argument("--friction", type=_numbers, default=0.0, metavar="F[,...]",
                   help="Coulomb joint friction in the plant [N m], one number (every joint) or nv")
    g.add_argument("--push", type=_push, action="append", default=[], metavar="T,DUR,FX,FY,FZ[,FRAME]",
                   help="a force [N, world axes] at a frame's origin (default: the root body) from time T [s] for "
                        "DUR seconds (repeatable)")
    g.add_argument("--disturbance-seed", type=_nonnegative_int, default=0, metavar="SEED",
                   help="seed of the measurement noise")


def disturbances_from_args(args) -> Disturbances | None:
    """The :class:`Disturbances` of parsed options (``None`` when none is set); ``ValueError`` if invalid.

    Options missing from ``args`` (a namespace built elsewhere) take their defaults.
    """
    def get(name, default):
        return getattr(args, name, default)

    d = Disturbances(noise_q=get("noise_q", 0.0), noise_v=get("noise_v", 0.0), delay=get("delay", 0),
                     mass_scale=get("mass_scale", 1.0), link_mass_scale=dict(get("link_mass_scale", [])),
                     payload=dict(get("payload", [])), damping=get("damping", 0.0), friction=get("friction", 0.0),
                     pushes=tuple(get("push", [])), seed=get("disturbance_seed", 0))
    return d if d.active or d.seed else None
