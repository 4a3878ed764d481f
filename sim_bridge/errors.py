"""Exception tree of sim_bridge.

::

    SimBridgeError              base of everything raised on purpose by sim_bridge
    +-- ConfigError             bad command line or mission file (the user misused it): exit 2
"""

from __future__ import annotations


class SimBridgeError(Exception):
    """Base class of sim_bridge errors."""


class ConfigError(SimBridgeError):
    """A bad option or mission file; the message is one line naming the field and what was expected."""
