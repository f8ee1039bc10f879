"""The project's exception vocabulary: one root, :class:`FdiError`, for every error a user can act on.

Each error subclasses a builtin too (``ValueError`` for bad input, ``RuntimeError``
for a run that went wrong), and its message names the file, key or service at
fault and, where there is one, the fix. The CLI catches :class:`FdiError` alone
and prints the message without a traceback.
"""

from __future__ import annotations


class FdiError(Exception):
    """The root of every error ``fdi`` reports to a user."""


class ScenarioError(FdiError, ValueError):
    """A scenario file (or an override) is invalid; the message names file, key and expectation."""


class ThresholdsError(FdiError, ValueError):
    """A thresholds file is missing a channel, malformed, or belongs to another fleet."""


class ProtocolError(FdiError, ValueError):
    """A payload or key expression does not follow the protocol; the message says what is wrong."""


class RecordingError(FdiError, ValueError):
    """A recording cannot be read or written; the message names the file."""


class UserError(FdiError, RuntimeError):
    """Any other error a user can fix (no such run, a run in the wrong state)."""


class DeployError(FdiError, RuntimeError):
    """A service failed to start, to become ready, or died beyond its restart policy."""


__all__ = [
    "DeployError",
    "FdiError",
    "ProtocolError",
    "RecordingError",
    "ScenarioError",
    "ThresholdsError",
    "UserError",
]
