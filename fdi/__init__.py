"""fdi: distributed fault detection and isolation for a fleet of unicycle robots."""

__version__ = "0.1.0"
