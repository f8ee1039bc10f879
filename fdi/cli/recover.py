"""``fdi recover``: a valid MCAP file rebuilt from a killed recorder's file."""

from __future__ import annotations

import argparse

HELP = "rebuild a valid MCAP file from a killed recorder's file"
DESCRIPTION = "Keep every complete chunk of RECORDING (a recorder killed mid-write leaves no footer) in a new file."


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording")
    p.add_argument("-o", "--output", help="default: RECORDING.recovered.mcap")


def main(args: argparse.Namespace) -> int:
    from pathlib import Path

    from fdi.cli.options import out
    from fdi.recorder.recover import recover

    dst = Path(args.output) if args.output else Path(args.recording).with_suffix(".recovered.mcap")
    out(recover(args.recording, dst).describe(dst))
    return 0
