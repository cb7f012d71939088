"""Make the README's figures: a short closed-loop run of each experiment, its PNGs made small.

    .venv/bin/python tools/readme_figures.py            # writes docs/figures/*.png (about a minute)

Runs the swing-up (C/GMRES, MuJoCo plant, the defaults of ``idmpc swingup``) and ANYmal's twist under the
Newton solver (the 14 s default run, MuJoCo plant, one snapshot), then writes each figure downscaled to ``--width``
pixels and quantised to a 64-colour palette, so that all of them together stay well under 500 KB. The
runs' full-size outputs (logs, JSON summaries) go to a temporary directory and are discarded.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from PIL import Image  # noqa: E402  (matplotlib's dependency)

from idmpc.experiments.anymal import AnymalSettings, run_anymal  # noqa: E402
from idmpc.experiments.swingup import SwingupSettings, run_swingup  # noqa: E402

BUDGET_BYTES = 500_000


def shrink(src: str | Path, dst: Path, width: int) -> int:
    """Write ``src`` to ``dst`` at ``width`` pixels wide, as a 64-colour palette PNG; return its size."""
    with Image.open(src) as im:
        im = im.convert("RGB")
        if im.width > width:
            im = im.resize((width, round(im.height * width / im.width)), Image.LANCZOS)
        im.quantize(colors=64, method=Image.Quantize.MEDIANCUT).save(dst, optimize=True)
    return dst.stat().st_size


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "figures",
                   help="where the small PNGs go (default: docs/figures)")
    p.add_argument("--width", type=int, default=800, help="width of each figure in pixels (default 800)")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        swing = run_swingup(SwingupSettings(), out_dir=Path(tmp) / "swingup", progress=False)
        anymal = run_anymal(AnymalSettings(controller="newton"), out_dir=Path(tmp) / "anymal",
                            progress=False, snapshots=True)
        figures = {"swingup.png": swing["files"]["figure"], "anymal_base.png": anymal["files"]["fig4"],
                   "anymal_snapshot.png": anymal["files"]["snapshots"][len(anymal["files"]["snapshots"]) // 2]}
        sizes = {name: shrink(src, args.out / name, args.width) for name, src in figures.items()}
    for name, size in sizes.items():
        print(f"{args.out / name}: {size / 1e3:.0f} KB")
    total = sum(sizes.values())
    print(f"total {total / 1e3:.0f} KB (budget {BUDGET_BYTES / 1e3:.0f} KB); swing-up success: "
          f"{swing['success']}, ANYmal success: {anymal['success']}")
    if total > BUDGET_BYTES:
        print(f"the figures take {total} bytes, more than {BUDGET_BYTES}: lower --width", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
