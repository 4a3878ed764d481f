"""The SITL launcher boots real firmware where the mission says, with distinct ids, and stops it."""

from __future__ import annotations

from pathlib import Path

import pymap3d
import pytest

from companion.fly import sitl
from companion.mission import load_mission
from tests.sitl.conftest import processes_under

pytestmark = pytest.mark.sitl

# Three vehicles tens of metres apart, south-east hemisphere, a fixed formation heading.
LAUNCH = """\
schema_version: 1
name: sitl_launch
origin: {lat_deg: -35.363261, lon_deg: 149.165230, alt_m: 584.0}
vehicles:
  - {id: A, start_m: [0.0, 0.0, 10.0]}
  - {id: B, start_m: [-40.0, 25.0, 10.0]}
  - {id: C, start_m: [35.0, -30.0, 10.0]}
leader: A
target_m: [0.0, 60.0, 10.0]
formation:
  heading: fixed
  heading_deg: 60.0
  slots:
    - {vehicle: B, offset_m: [-6.0, 4.0, 0.0]}
    - {vehicle: C, offset_m: [-6.0, -4.0, 0.0]}
"""


# How far the autopilot's home and position may lie from the computed home [m], across and up.
# ArduCopter SITL reports them 0.1 m off. PX4 SIH's GPS wanders (see the firmware notes: about
# +-0.5 m): over 9 boots its home at "pre-arm good" was 0.28-0.95 m off (up to 1.5 m a few
# seconds earlier), and one CI run saw 1.53 m (in 3-D); a GPS's altitude wanders more than its
# horizontal position, so the two are bounded apart. A wrong home is off by far more
# (PX4's default home, Zurich, lies about 16,500 km from this mission's origin).
TOLERANCE_M = {"arducopter": (1.0, 1.0), "px4": (2.0, 3.0)}


async def boot_and_check(fw: sitl.Firmware, tmp_path: Path, base: int) -> None:
    path = tmp_path / "launch.yaml"
    path.write_text(LAUNCH)
    mission = load_mission(path)
    specs = sitl.plan_instances(
        fw, mission, tmp_path / "sitl", instance_base=base, start_time_s=sitl.next_start_second()
    )
    async with sitl.SitlFleet(specs) as fleet:
        results = await fleet.wait_ready(until="position", timeout_s=100.0)
    assert fleet.running() == []
    assert processes_under(tmp_path) == []
    o = mission.origin
    for spec, vehicle in zip(specs, mission.vehicles, strict=True):
        r = results[spec.vehicle_id]
        assert r.sysid == spec.instance + 1, spec.name
        assert r.home is not None and r.position is not None
        # where the autopilot says it is, in the mission frame: at its start, on the ground
        for seen in (r.home, r.position):
            e, n, u = pymap3d.geodetic2enu(*seen, o.lat_deg, o.lon_deg, o.alt_m)
            across = ((e - vehicle.start_m[0]) ** 2 + (n - vehicle.start_m[1]) ** 2) ** 0.5
            off = (across**2 + u**2) ** 0.5
            h_tol, v_tol = TOLERANCE_M[fw.kind]
            assert across < h_tol and abs(u) < v_tol, (
                f"{spec.name}: {seen} is {across:.2f} m across and {u:+.2f} m up from its start"
            )
            assert sitl.distance_m(spec.home, seen) == pytest.approx(off, abs=0.01)
    assert len({r.sysid for r in results.values()}) == len(specs)


@pytest.mark.timeout(150)
async def test_arducopter_boots_three_instances_at_their_homes(
    arducopter: sitl.Firmware, tmp_path: Path
) -> None:
    await boot_and_check(arducopter, tmp_path, base=0)


@pytest.mark.timeout(150)
async def test_px4_boots_three_instances_at_their_homes(px4: sitl.Firmware, tmp_path: Path) -> None:
    await boot_and_check(px4, tmp_path, base=0)
