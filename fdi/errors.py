"""The project's exception vocabulary and exit codes: one root, :class:`FdiError`, for every error a user can act on.

Each error subclasses a builtin too (``ValueError`` for bad input, ``RuntimeError``
for a run that went wrong), and its message names the file, key or service at
fault and, where there is one, the fix. Each class carries the exit code that
``fdi`` ends with when it reports one (:attr:`FdiError.exit_code`); the CLI
catches :class:`FdiError` alone, prints the message without a traceback and
exits with that code.

Messages from the model layers speak of scenario keys (``faults.robot``,
``diagnoser.detector``); the command line, which knows which flag set a key,
puts the flag in front.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import ClassVar, Final

#: Exit codes of ``fdi`` commands and of the services ``fdi up`` starts.
EXIT_OK: Final = 0
#: A run that failed (a service died, no summary, an incomplete run).
EXIT_FAILED: Final = 1
#: A user error: bad scenario, thresholds, recording or arguments (the message says which).
EXIT_USAGE: Final = 2
#: A lockstep robot whose neighbour stopped sending.
EXIT_STUCK: Final = 3
#: A robot whose scenario ``crash`` fault fired; deploy does not restart it.
EXIT_CRASHED: Final = 70
#: Interrupted by Ctrl-C or SIGTERM, shut down cleanly.
EXIT_INTERRUPTED: Final = 130
#: Exit status when stdout was closed by its reader (128 + SIGPIPE, as a shell reports it).
EXIT_BROKEN_PIPE: Final = 141


def shown(value: object, width: int = 80, kind: bool = False) -> str:
    """``value`` as an error message quotes it: its ``repr`` cut to ``width`` characters, after its type if ``kind``."""
    text = repr(value)
    if len(text) > width:
        text = text[: width - 3] + "..."
    return f"{type(value).__name__} {text}" if kind else text


def listed(names: Sequence[str], most: int = 12) -> str:
    """``names`` joined with commas, or for a long list its first and last few and their count
    (an error about a fleet of 100,000 robots names a few of them, not all)."""
    if len(names) <= most:
        return ", ".join(names)
    head = ", ".join(names[: most - 2])
    return f"{head}, ..., {', '.join(names[-2:])} ({len(names)} in all)"


class FdiError(Exception):
    """The root of every error ``fdi`` reports to a user; ``exit_code`` is what ``fdi`` then exits with."""

    exit_code: ClassVar[int] = EXIT_USAGE

    def prefixed(self, where: str) -> FdiError:
        """The same error, of the same class, with ``where: `` in front (a flag, a file)."""
        return type(self)(f"{where}: {self}")


class ScenarioError(FdiError, ValueError):
    """A scenario file (or an override) is invalid; the message names file, key and expectation."""


class ThresholdsError(FdiError, ValueError):
    """A thresholds file is missing a channel, malformed, or belongs to another fleet."""


class ProtocolError(FdiError, ValueError):
    """A payload or key expression does not follow the protocol; the message says what is wrong."""


class RecordingError(FdiError, ValueError):
    """A recording cannot be read or written; the message names the file."""


class UserError(FdiError, RuntimeError):
    """Any other error a user can fix (a bad option, a run in the wrong state)."""


class ControlError(UserError):
    """No such run, or the run is not in a state the command (ps, logs, inject, down) can act on."""


class DeployError(FdiError, RuntimeError):
    """A service failed to start, to become ready, or died beyond its restart policy; or a child run failed."""

    exit_code: ClassVar[int] = EXIT_FAILED


class Interrupted(FdiError):
    """Ctrl-C or SIGTERM arrived: what was running has been shut down cleanly."""

    exit_code: ClassVar[int] = EXIT_INTERRUPTED


__all__ = [
    "EXIT_BROKEN_PIPE",
    "EXIT_CRASHED",
    "EXIT_FAILED",
    "EXIT_INTERRUPTED",
    "EXIT_OK",
    "EXIT_STUCK",
    "EXIT_USAGE",
    "ControlError",
    "DeployError",
    "FdiError",
    "Interrupted",
    "ProtocolError",
    "RecordingError",
    "ScenarioError",
    "ThresholdsError",
    "UserError",
    "listed",
    "shown",
]
