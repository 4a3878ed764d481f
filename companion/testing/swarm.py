"""A whole mission in one event loop: one Companion per vehicle over fakes (InProcessSwarm)."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import pymap3d

from companion.fly.phases import Phase
from companion.mavlink.api import VehicleLink
from companion.mavlink.types import GeoPoint
from companion.mission import Mission
from companion.runtime import Companion, CompanionConfig
from companion.testing.bus import InMemoryBus
from companion.testing.link import FakeVehicleLink


def start_origin(mission: Mission, vehicle_id: str) -> GeoPoint:
    """The geodetic point on the ground below a vehicle's mission start: where its fake
    autopilot boots, and so its EKF origin (every vehicle has its own, as in PX4 SITL)."""
    start = mission.vehicles[mission.vehicle_ids.index(vehicle_id)].start_m
    o = mission.origin
    lat, lon, alt = pymap3d.enu2geodetic(start[0], start[1], 0.0, o.lat_deg, o.lon_deg, o.alt_m)
    return GeoPoint(float(lat), float(lon), float(alt))


class InProcessSwarm:
    """``links`` (one FakeVehicleLink per vehicle, at its start), ``bus`` (one InMemoryBus)
    and ``companions`` (one Companion per vehicle, config ``cfg`` fields as given) for
    ``mission``, all on ``clock`` (a VirtualClock's ``time`` in tests). Change a link's
    knobs or a companion's config before ``run``; ``run()`` flies them all and returns each
    one's exit status; ``phases(vid)`` is the phases a companion went through."""

    def __init__(
        self,
        mission: Mission,
        *,
        clock: Callable[[], float],
        log_dir: Path | None = None,
        link_options: dict[str, Any] | None = None,
        **cfg: Any,
    ) -> None:
        self.mission = mission
        self.bus = InMemoryBus()
        self.clock = clock
        self.links: dict[str, FakeVehicleLink] = {
            vid: FakeVehicleLink(
                start_origin(mission, vid),
                name=vid,
                sysid=i + 1,
                clock=clock,
                **(link_options or {}),
            )
            for i, vid in enumerate(mission.vehicle_ids)
        }
        base = CompanionConfig(
            mission_path=Path(f"{mission.name}.yaml"),
            vehicle_id=mission.vehicle_ids[0],
            connect="udpin://127.0.0.1:14540",  # never opened: the fake link stands in
            broker="mqtt://127.0.0.1:1883",  # never opened: the in-memory bus stands in
        )
        base = dataclasses.replace(base, **cfg)
        self.companions: dict[str, Companion] = {}
        for vid in mission.vehicle_ids:
            c = dataclasses.replace(
                base, vehicle_id=vid, log_dir=None if log_dir is None else log_dir / vid
            )
            self.companions[vid] = Companion(
                c,
                mission,
                open_link=self._opener(vid),
                bus_transport=self.bus,
                clock=clock,
            )

    def _opener(
        self, vid: str
    ) -> Callable[[CompanionConfig, str], contextlib.AbstractAsyncContextManager[VehicleLink]]:
        @contextlib.asynccontextmanager
        async def open_fake(cfg: CompanionConfig, name: str) -> AsyncIterator[VehicleLink]:
            async with self.links[vid] as link:
                yield link

        return open_fake

    async def run(self) -> dict[str, int]:
        """Fly every companion to its end (concurrently, in one TaskGroup)."""
        async with asyncio.TaskGroup() as tg:
            tasks = {vid: tg.create_task(c.run()) for vid, c in self.companions.items()}
        return {vid: t.result() for vid, t in tasks.items()}

    def phases(self, vid: str) -> list[str]:
        """The phases companion ``vid`` passed through, in order (connect first)."""
        return [Phase.CONNECT.value] + [p.value for _, p, _ in self.companions[vid].machine.history]
