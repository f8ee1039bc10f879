"""fdi: distributed fault detection and isolation for a fleet of unicycle robots.

Subpackages, bottom to top (each imports only those below it): ``fdi.protocol``
(keys, messages, codec), ``fdi.base`` (scenario, service shell, trace),
``fdi.agents`` (the robot), ``fdi.diagnoser``, ``fdi.recorder``, ``fdi.deploy``;
``fdi.cli`` is the command line. Importing ``fdi`` imports none of them.
"""

__version__ = "0.1.0"
