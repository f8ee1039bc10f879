"""``fdi diagnose``: a recording diagnosed again, maybe with other thresholds, detector or decision rule."""

from __future__ import annotations

import argparse

HELP = "re-run the diagnoser on a recording"
DESCRIPTION = (
    "Read RECORDING.mcap (scenario, faults and residuals are in it) and diagnose it again, possibly with other "
    "thresholds or another detector."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from fdi.cli.options import add_detector

    p.add_argument("recording")
    p.add_argument("--thresholds", metavar="FILE", help="default: calibrate on the recording's scenario")
    add_detector(p)
    p.add_argument("--json", action="store_true")


def main(args: argparse.Namespace) -> int:
    import json

    from fdi.api import diagnose, read_recording
    from fdi.cli.options import announce_calibration, flag, out
    from fdi.diagnoser.summary import format_summary

    rec = read_recording(args.recording)
    if not args.thresholds:
        announce_calibration(rec.scenario)
    with flag("--detector/--decision" if args.detector or args.decision else None):
        diagnosis = diagnose(rec, args.thresholds, args.detector, args.decision)
    summary = diagnosis.to_dict() | {"recording": str(args.recording), "messages": rec.trace.counts()}
    out(json.dumps(summary) if args.json else format_summary(summary, rec.scenario))
    return 0
