"""sim_bridge: a MAVLink point-mass emulator that speaks like PX4 or ArduCopter.

Data flow: MAVLink in (``server``) -> ``protocol`` (personality) -> ``vehicle`` (autopilot
state machine) -> ``physics`` (vectorised point mass) -> ``protocol`` telemetry -> MAVLink out.
Everything except ``server`` and ``__main__`` is pure: time and random generators are parameters.
"""

from __future__ import annotations

__all__: list[str] = []
