"""The residual channels the diagnoser watches on every robot, and their families."""

from __future__ import annotations

from typing import Final

from fdi.protocol.messages import Residual

REFERENCE: Final = ("ref_x", "ref_y", "ref_theta", "ref_v")
INNOVATION: Final = ("innov_x", "innov_y")
NIS: Final = "nis"
CHANNELS: Final = (*REFERENCE, *INNOVATION, NIS)


def values(msg: Residual) -> dict[str, float]:
    """Channel name -> value of one residual message."""
    return {
        "ref_x": msg.ref[0],
        "ref_y": msg.ref[1],
        "ref_theta": msg.ref[2],
        "ref_v": msg.ref[3],
        "innov_x": msg.innov[0],
        "innov_y": msg.innov[1],
        "nis": msg.nis,
    }


def family(channel: str) -> str:
    """``reference`` or ``innovation``."""
    return "reference" if channel in REFERENCE else "innovation"
