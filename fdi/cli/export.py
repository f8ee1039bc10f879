"""``fdi export``: a recording rewritten in Foxglove's own schemas."""

from __future__ import annotations

import argparse

HELP = "rewrite a recording for the Foxglove app, or as a rosbag2 for ROS 2 tools"
DESCRIPTION = (
    "Read RECORDING.mcap (msgpack, which Foxglove does not decode) and write OUT.mcap with Foxglove's own schemas "
    "for the poses (FrameTransform and PoseInFrame per robot, true and estimated) and JSON channels with JSON "
    "schemas for the residuals, the calibrated bands, the diagnosis events (also as Log messages) and every other "
    "message, at the recording's log times. With --rosbag2 DIR: a rosbag2 folder (MCAP storage, CDR) with the "
    "ROS 2 bridge's topics: /diagnostics, /fdi/events, /<r>/pose, /<r>/estimate (docs/ros2.md)."
)
EPILOG = """examples:
  fdi export runs/latest/recording.mcap -o paper.foxglove.mcap   # then open it in Foxglove
  fdi export runs/latest/recording.mcap --rosbag2 paper_bag/     # then: ros2 bag info paper_bag/"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording")
    form = p.add_mutually_exclusive_group()
    form.add_argument("-o", "--output", metavar="OUT", help="default: RECORDING.foxglove.mcap beside it")
    form.add_argument("--rosbag2", metavar="DIR", help="write a rosbag2 folder DIR instead (it must not exist)")
    p.add_argument("--force", action="store_true", help="with --rosbag2: replace DIR if it is a rosbag2 already")
    p.add_argument(
        "--thresholds", metavar="FILE", help="thresholds for the bands (default: thresholds.json beside the recording)"
    )


def main(args: argparse.Namespace) -> int:
    from pathlib import Path

    from fdi.cli.options import out
    from fdi.foxglove_bridge.export import default_output, export

    src = Path(args.recording)
    if args.rosbag2:
        from fdi.ros2.rosbag import export_rosbag2

        out(export_rosbag2(src, args.rosbag2, args.thresholds, overwrite=args.force).describe())
        return 0
    out(export(src, Path(args.output) if args.output else default_output(src), args.thresholds).describe())
    return 0
