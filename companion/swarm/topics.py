"""Topic names of the swarm bus, all under one prefix per mission: iapf/<mission>/..."""

from __future__ import annotations

from dataclasses import dataclass

ROOT = "iapf"


@dataclass(frozen=True, slots=True)
class Topics:
    """Topic names for one mission.

    iapf/<mission>/<id>/state   vehicle state, >= 10 Hz, QoS 0, not retained
    iapf/<mission>/<id>/status  phase and liveness, QoS 1, retained; the MQTT last-will says offline
    iapf/<mission>/cmd          swarm commands (abort, hold, land, rtl, resume), QoS 1, not retained
    """

    mission: str

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.mission}"

    def state(self, vehicle_id: str) -> str:
        return f"{self.prefix}/{vehicle_id}/state"

    def status(self, vehicle_id: str) -> str:
        return f"{self.prefix}/{vehicle_id}/status"

    @property
    def all_status(self) -> str:
        return f"{self.prefix}/+/status"

    @property
    def all_state(self) -> str:
        return f"{self.prefix}/+/state"

    @property
    def cmd(self) -> str:
        return f"{self.prefix}/cmd"

    def parse(self, topic: str) -> tuple[str, str] | None:
        """(vehicle_id, kind) for a vehicle topic, ("", "cmd") for the command topic, else None."""
        if topic == self.cmd:
            return ("", "cmd")
        head = self.prefix + "/"
        if not topic.startswith(head):
            return None
        parts = topic[len(head) :].split("/")
        if len(parts) == 2 and parts[1] in ("state", "status") and parts[0]:
            return (parts[0], parts[1])
        return None
