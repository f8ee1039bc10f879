"""The project's exception vocabulary."""


class ScenarioError(ValueError):
    """A scenario file (or an override) is invalid; the message names file, key and expectation."""


class ThresholdsError(ValueError):
    """A thresholds file is missing a channel, malformed, or belongs to another fleet."""


class UserError(RuntimeError):
    """Any other error a user can fix (no such run, recording unreadable); printed without a traceback."""
