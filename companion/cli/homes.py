"""`iapf homes MISSION`: each vehicle's home (its start point on the ground) for SITL or the field."""

from __future__ import annotations

import argparse
from pathlib import Path

from companion.cli.common import load_or_report

FORMATS = ("ardupilot", "px4", "px4-env", "csv")


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "homes",
        help="print each vehicle's home (start point on the ground) as WGS-84 coordinates",
        description=(
            "Print one home per vehicle, in mission order: the vehicle's start_m (x east, "
            "y north) on the ground (z = 0) of the mission frame at its origin. "
            "ardupilot: 'lat,lon,alt,heading' lines (an ArduPilot SITL --home, or a home-list "
            "file); px4: 'LAT,LON,ALT' lines (PX4_HOME_LAT/LON/ALT); px4-env: those as shell "
            "assignments; csv: id,lat,lon,alt. Altitudes AMSL [m], the heading is the "
            "formation's [deg, clockwise from north]. Exit 2 on a bad mission file."
        ),
    )
    p.add_argument("file", type=Path, metavar="MISSION", help="mission YAML file")
    p.add_argument("--format", choices=FORMATS, default="ardupilot", help="output format")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from companion.fly.sitl import mission_homes

    mission = load_or_report(args.file)
    if mission is None:
        return 2
    homes = mission_homes(mission)
    if args.format == "csv":
        print("id,lat,lon,alt")
    for h in homes:
        if args.format == "ardupilot":
            print(h.ardupilot)
        elif args.format == "px4":
            print(h.px4)
        elif args.format == "px4-env":
            lat, lon, alt = h.px4.split(",")
            print(f"PX4_HOME_LAT={lat} PX4_HOME_LON={lon} PX4_HOME_ALT={alt}")
        else:
            print(f"{h.vehicle_id},{h.px4}")
    return 0
