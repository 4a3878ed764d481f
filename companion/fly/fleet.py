"""Fleet files: which autopilot link each vehicle of a mission flies on, and the swarm broker.

    fleet_version: 1
    broker: mqtt://192.168.1.10:1883        # optional: default, `iapf fly` starts its own
    vehicles:                                # every vehicle of the mission, by id
      L:  {connect: "serial:///dev/ttyUSB0:57600", autopilot: px4}
      F1: {connect: "udpin://0.0.0.0:14541", autopilot: ardupilot}
      F2: "udp:0.0.0.0:14542"                # shorthand: the connection only
      F3: {connect: "udpin://0.0.0.0:14543", signing_key: keys/F3.key, provision: true}
    security: {keys: keys/}                  # optional: the swarm bus's keys, TLS, credentials

Connections take MAVSDK's URLs or pymavlink's strings (companion.mavlink.url). ``autopilot``
is what the vehicle is expected to be, recorded in the run folder; the companion itself reads
the real one from the HEARTBEAT. ``signing_key`` (a path relative to the fleet file) signs that
vehicle's MAVLink 2 (its companion's ``--signing-key``); ``provision: true`` first sends the key
to the autopilot over SETUP_SIGNING (``--provision-signing``; only over a link nobody else hears).
``security`` is the swarm bus's (docs/security.md): ``keys`` a folder from `iapf security keys`
(default: fresh keys in the run folder, RUN/keys), or ``insecure: true`` for an unsigned bus;
``broker_ca``, ``broker_cert``, ``broker_key``, ``broker_credentials`` as `iapf fly`'s
``--broker-*`` options (which, like ``--keys`` and ``--insecure``, override the file). Paths are
relative to the fleet file. The file is read as hostile input, like a mission file
(companion.mission.yamlread).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, Strict, ValidationError, model_validator

from companion.errors import MissionError, UsageError
from companion.mavlink.signing import load_key
from companion.mavlink.url import parse_link_url
from companion.mission import Mission, yamlread
from companion.mission.loader import format_error, loc_path
from companion.security.keys import SWARM_KEYS
from companion.swarm.bus import parse_broker_url

Ident = Annotated[str, Strict(), Field(pattern=r"^[A-Za-z0-9_-]{1,32}$")]


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class FleetVehicle(_Model):
    connect: Annotated[str, Strict()]
    autopilot: Literal["px4", "ardupilot"] | None = None
    signing_key: Annotated[str, Strict(), Field(min_length=1, max_length=4096)] | None = None
    provision: Annotated[bool, Strict()] = False

    @model_validator(mode="before")
    @classmethod
    def _url_only(cls, data: object) -> object:
        return {"connect": data} if isinstance(data, str) else data


PathText = Annotated[str, Strict(), Field(min_length=1, max_length=4096)]


class FleetSecurity(_Model):
    """The swarm bus's security (module docstring); paths relative to the fleet file."""

    keys: PathText | None = None
    insecure: Annotated[bool, Strict()] = False
    broker_ca: PathText | None = None
    broker_cert: PathText | None = None
    broker_key: PathText | None = None
    broker_credentials: PathText | None = None

    def path(self, name: str, folder: Path) -> Path | None:
        value = getattr(self, name)
        return None if value is None else folder / value


class Fleet(_Model):
    """A whole fleet file (module docstring)."""

    fleet_version: Literal[1]
    broker: Annotated[str, Strict()] | None = None
    vehicles: dict[Ident, FleetVehicle]
    security: FleetSecurity = Field(default_factory=FleetSecurity)

    def signing_keys(self, folder: Path) -> dict[str, Path]:
        """Each signed vehicle's MAVLink 2 key file; relative paths start at ``folder``, the
        fleet file's."""
        return {vid: folder / v.signing_key
                for vid, v in self.vehicles.items() if v.signing_key is not None}  # fmt: skip

    def provision_signing(self) -> frozenset[str]:
        """The vehicles whose autopilot gets its key over SETUP_SIGNING first."""
        return frozenset(vid for vid, v in self.vehicles.items() if v.provision)


def load_fleet(path: Path, mission: Mission) -> Fleet:
    """Read and validate ``path`` against ``mission``; raise MissionError listing every problem
    (one line each, naming the field and what was expected)."""
    source = str(path)
    try:
        data = yamlread.construct(yamlread.compose(yamlread.read_text(path)))
    except OSError as exc:
        raise MissionError(source, [f"cannot read fleet file ({exc.strerror or exc})"]) from None
    except UnicodeDecodeError:
        raise MissionError(source, ["not UTF-8 text (expected a fleet YAML file)"]) from None
    except yamlread.YamlRefused as exc:
        raise MissionError(source, [str(exc).replace("mission file", "fleet file")]) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}: " if mark is not None else ""
        raise MissionError(source, [f"{where}YAML syntax error"]) from None
    try:
        fleet = Fleet.model_validate(data)
    except ValidationError as exc:
        raise MissionError(source, [_problem(e) for e in exc.errors()]) from None
    problems = cross_check(fleet, mission, path.parent)
    if problems:
        raise MissionError(source, problems)
    return fleet


def _problem(err: Mapping[str, Any]) -> str:
    if err.get("type") == "extra_forbidden":
        return f"{loc_path(tuple(err.get('loc', ())))}: unknown field"
    if err.get("type") in ("model_type", "dict_type") and not err.get("loc"):
        return "expected a mapping with fleet_version, vehicles, broker, security"
    return format_error(err)


def cross_check(fleet: Fleet, mission: Mission, folder: Path = Path()) -> list[str]:
    """What the schema cannot see: URLs, key files (relative to ``folder``), and the fleet
    against the mission's vehicles."""
    out: list[str] = []
    if fleet.broker is not None:
        try:
            parse_broker_url(fleet.broker)
        except UsageError as exc:
            out.append(f"broker: {exc}")
    for vid, veh in fleet.vehicles.items():
        try:
            parse_link_url(veh.connect)
        except UsageError as exc:
            out.append(f"vehicles.{vid}.connect: {exc}")
    sec = fleet.security
    if sec.insecure and sec.keys is not None:
        out.append("security: insecure: true does not go with keys")
    if sec.keys is not None and not (folder / sec.keys / SWARM_KEYS).is_file():
        out.append(
            f"security.keys: {folder / sec.keys}: no {SWARM_KEYS} there (expected a folder "
            "written by `iapf security keys`)"
        )
    for name in ("broker_ca", "broker_cert", "broker_key", "broker_credentials"):
        path = sec.path(name, folder)
        if path is not None and not path.is_file():
            out.append(f"security.{name}: {path}: no such file")
    for vid, veh in fleet.vehicles.items():
        if veh.provision and veh.signing_key is None:
            out.append(f"vehicles.{vid}.provision: needs a signing_key to send")
    for vid, key_path in fleet.signing_keys(folder).items():
        try:
            load_key(key_path)
        except UsageError as exc:
            out.append(f"vehicles.{vid}.signing_key: {str(exc).removeprefix('--signing-key ')}")
    ids = mission.vehicle_ids
    missing = [vid for vid in ids if vid not in fleet.vehicles]
    if missing:
        out.append(
            f"vehicles: no connection for {', '.join(missing)} of mission {mission.name} "
            f"(expected one entry per vehicle: {', '.join(ids)})"
        )
    extra = [vid for vid in fleet.vehicles if vid not in ids]
    if extra:
        out.append(f"vehicles: {', '.join(extra)} not in mission {mission.name}")
    return out
