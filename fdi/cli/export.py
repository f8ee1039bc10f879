"""``fdi export``: a recording rewritten in Foxglove's own schemas."""

from __future__ import annotations

import argparse

HELP = "rewrite a recording for the Foxglove app: poses, residuals, bands, diagnosis"
DESCRIPTION = (
    "Read RECORDING.mcap (msgpack, which Foxglove does not decode) and write OUT.mcap with Foxglove's own schemas "
    "for the poses (FrameTransform and PoseInFrame per robot, true and estimated) and JSON channels with JSON "
    "schemas for the residuals, the calibrated bands, the diagnosis events (also as Log messages) and every other "
    "message, at the recording's log times."
)
EPILOG = "example: fdi export runs/latest/recording.mcap -o paper.foxglove.mcap   (then open it in Foxglove)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording")
    p.add_argument("-o", "--output", metavar="OUT", help="default: RECORDING.foxglove.mcap beside it")
    p.add_argument(
        "--thresholds", metavar="FILE", help="thresholds for the bands (default: thresholds.json beside the recording)"
    )


def main(args: argparse.Namespace) -> int:
    from pathlib import Path

    from fdi.cli.options import out
    from fdi.foxglove_bridge.export import default_output, export

    src = Path(args.recording)
    out(export(src, Path(args.output) if args.output else default_output(src), args.thresholds).describe())
    return 0
