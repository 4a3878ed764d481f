"""Record reference traces from real SITL (ArduCopter SITL or PX4 SIH) for the emulator tests.

Starts ONE SITL instance, waits until it is ready (EKF origin / GPS_GLOBAL_ORIGIN, armable),
arms, takes off to 10 m with the autopilot's own takeoff command (recorded: case ``takeoff``),
records 30 s of the autopilot's own hold (``hover``: ArduCopter GUIDED position hold, PX4
AUTO.LOITER), then flies each profile of ``sim_bridge.reference_traces`` with
SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED, type_mask 3079 = velocity + acceleration
feed-forward) at 25 Hz, in GUIDED (ArduCopter) / OFFBOARD (PX4: setpoints are streamed before
the switch), holding a few seconds between profiles. Then it lands and stops SITL, always
(also on error or Ctrl-C). One file per case: ``OUT/<autopilot>/<case>.csv`` (format:
``sim_bridge.reference_traces``), plus ``OUT/<autopilot>/summary.json`` with the printed numbers.

The firmware is not part of the project: give it with ``--arducopter-dir`` / IAPF_ARDUCOPTER_SITL
(a folder with the ``arducopter`` binary, its ``copter.parm`` and ``stop_arducopter.sh``, or the
binary itself) or ``--px4-dir`` / IAPF_PX4_SITL (a folder with ``start_px4_sih.sh`` and the PX4
build, ``bin/px4`` + ``etc/``; ``--px4-build-dir`` if the build is elsewhere).

ArduCopter: ``start_arducopter.sh N`` always starts instances 0..N-1, so to run only instance I
the recorder launches the binary itself with the same arguments that script passes (model +,
--instance I, --sysid I+1, --home, --defaults copter.parm, --serial0 tcp:0, --start-time),
records the PID in SITL_RUNDIR/i<I>/pid like the script, and stops it with
``stop_arducopter.sh`` (SITL_RUNDIR set) when that script is there, else by that PID.

Examples::

    python benchmarks/record_sitl_traces.py --autopilot arducopter --arducopter-dir DIR \
        --instance 7 --rundir /tmp/rec-arducopter --out tests/data/sitl
    python benchmarks/record_sitl_traces.py --autopilot px4 --px4-dir DIR \
        --instance 8 --rundir /tmp/rec-px4 --out tests/data/sitl
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim_bridge import reference_traces as rt  # noqa: E402

F64 = rt.F64

HOMES = {
    "arducopter": "-35.363261,149.165230,584,353",
    "px4": "47.397742,8.545594,488",
}
AC_GUIDED, AC_LAND = 4, 9
PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD = 4, 6
PX4_SUB_TAKEOFF, PX4_SUB_LOITER, PX4_SUB_LAND = 2, 3, 6
PREROLL_S = 1.0  # zero-velocity setpoints streamed (and recorded, t_s < 0) before each profile
HOLD_BETWEEN_S = 4.0
LPOS_HZ = 50.0

CASE_NOTES = {
    "takeoff": "MAV_CMD_NAV_TAKEOFF to 10 m from the ground; t_s=0 at the command",
    "hover": "no setpoints: the autopilot's own hold (ArduCopter GUIDED position hold after "
    "takeoff, PX4 AUTO.LOITER), 30 s",
    "step": "0 for 1 s, 4 m/s north for 8 s, 0 for 6 s; acc ff 0",
    "ramp": "+1 m/s^2 north to 5 m/s (5 s), hold 5 m/s 4 s, -1 m/s^2 to 0 (5 s), 0 for 5 s; "
    "acc ff = dv/dt",
    "circle": "r=10 m, 3 m/s, 1.5 turns (10*pi s) heading north turning east, centripetal acc ff "
    "0.9 m/s^2, started directly; then 0 for 5 s",
    "climb": "1 m/s up (vd=-1) for 5 s, then 0 for 5 s; acc ff 0",
}


class Stop(Exception):
    """SIGTERM received."""


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


# --- SITL processes ----------------------------------------------------------------------------


def _wait_port(port: int, timeout: float, alive: Callable[[], bool]) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not alive():
            raise RuntimeError("SITL exited during start")
        with socket.socket() as s:
            s.settimeout(0.5)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.3)
    raise RuntimeError(f"port {port} not listening after {timeout} s")


class ArduCopterSitl:
    def __init__(self, where: Path, instance: int, home: str, rundir: Path, fresh: bool) -> None:
        where = where.resolve()
        folder = where if where.is_dir() else where.parent
        self.binary = folder / "arducopter" if where.is_dir() else where
        if not os.access(self.binary, os.X_OK):
            raise SystemExit(f"not an executable arducopter binary: {self.binary}")
        self.defaults = folder / "copter.parm"
        self.stop_script = folder / "stop_arducopter.sh"
        self.instance, self.home, self.rundir, self.fresh = instance, home, rundir, fresh
        self.dir = rundir / f"i{instance}"
        self.proc: subprocess.Popen[bytes] | None = None
        self.port = 5760 + 10 * instance
        self.url = f"tcp:127.0.0.1:{self.port}"
        self.sysid = instance + 1

    def start(self) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        pidf = self.dir / "pid"
        if pidf.exists():
            try:
                pid = int(pidf.read_text())
                os.kill(pid, 0)
                raise SystemExit(f"instance {self.instance} already running (pid {pid})")
            except (ValueError, ProcessLookupError):
                pass
        if self.fresh:
            (self.dir / "eeprom.bin").unlink(missing_ok=True)
        now = time.time()
        start_time = int(now) + 1
        time.sleep(start_time - now)
        args = [
            str(self.binary),
            "--model",
            "+",
            "--speedup",
            "1",
            "--instance",
            str(self.instance),
            "--home",
            self.home,
            "--serial0",
            "tcp:0",
            "--start-time",
            str(start_time),
            "--sysid",
            str(self.sysid),
        ]
        if self.defaults.exists():
            args[1:1] = ["--defaults", str(self.defaults)]
        (self.dir / "cmdline").write_text(" ".join(args) + "\n")
        with open(self.dir / "sitl.log", "wb") as out:
            self.proc = subprocess.Popen(
                args,
                cwd=self.dir,
                stdout=out,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                start_new_session=True,
            )
        pidf.write_text(f"{self.proc.pid}\n")
        log(
            f"arducopter instance {self.instance} pid {self.proc.pid} home {self.home} "
            f"tcp:{self.port} dir {self.dir}"
        )
        _wait_port(self.port, 30.0, lambda: self.proc is not None and self.proc.poll() is None)

    def stop(self) -> None:
        if self.proc is None:
            return
        if self.stop_script.exists():
            env = dict(os.environ, SITL_RUNDIR=str(self.rundir))
            r = subprocess.run(
                ["bash", str(self.stop_script)],
                env=env,
                capture_output=True,
                text=True,
                check=False,
            )
            log("stop_arducopter.sh: " + r.stdout.strip().replace("\n", "; "))
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.proc.wait()
        self.proc = None


class Px4Sitl:
    def __init__(
        self, where: Path, build: Path | None, instance: int, home: str, rundir: Path, fresh: bool
    ) -> None:
        where = where.resolve()
        self.script = where / "start_px4_sih.sh" if where.is_dir() else where
        if not self.script.exists():
            raise SystemExit(f"no start_px4_sih.sh: {self.script}")
        self.build = (build or self.script.parent).resolve()
        if not (self.build / "bin" / "px4").exists():
            raise SystemExit(f"no PX4 build (bin/px4) in {self.build}; give --px4-build-dir")
        if not 1 <= instance <= 9:
            raise SystemExit("PX4 instance must be 1..9")
        self.instance, self.home, self.rundir, self.fresh = instance, home, rundir, fresh
        self.dir = rundir / f"instance_{instance}"
        self.url = f"udpin:0.0.0.0:{14540 + instance}"
        self.sysid = instance + 1
        self.started = False

    def _shim_build(self) -> None:
        """A build whose ``bin/px4-<module>`` helpers are plain files (symlinks flattened by a
        copy) cannot run its startup script; make a working copy of bin/ in the run dir."""
        helper = self.build / "bin" / "px4-param"
        if not helper.exists() or os.access(helper, os.X_OK):
            return
        shim = self.rundir / "build"
        log(f"{self.build}/bin/px4-* are not executable; using a shim build in {shim}")
        (shim / "bin").mkdir(parents=True, exist_ok=True)
        src_px4 = self.build / "bin" / "px4"
        dst_px4 = shim / "bin" / "px4"
        if not dst_px4.exists() or dst_px4.stat().st_size != src_px4.stat().st_size:
            shutil.copy2(src_px4, dst_px4)
            dst_px4.chmod(0o755)
        for f in (self.build / "bin").iterdir():
            dst = shim / "bin" / f.name
            if f.name == "px4" or dst.exists() or dst.is_symlink():
                continue
            if f.name.startswith("px4-") and not f.name.endswith(".sh"):
                dst.symlink_to("px4")
            else:
                shutil.copy2(f, dst)
        etc = shim / "etc"
        if not etc.exists():
            etc.symlink_to(self.build / "etc")
        self.build = shim

    def start(self) -> None:
        self.rundir.mkdir(parents=True, exist_ok=True)
        self._shim_build()
        if self.fresh and self.dir.exists():
            for name in ("parameters.bson", "parameters_backup.bson"):
                (self.dir / name).unlink(missing_ok=True)
        r = subprocess.run(
            [
                "bash",
                str(self.script),
                "start",
                str(self.build),
                str(self.rundir),
                str(self.instance),
                self.home,
            ],
            capture_output=True,
            text=True,
            check=False,
            start_new_session=True,
            timeout=120,
        )
        self.started = True
        log("start_px4_sih.sh: " + r.stdout.strip().replace("\n", "; "))
        if r.returncode != 0:
            raise RuntimeError(f"start_px4_sih.sh failed: {r.stderr.strip()}")

    def stop(self) -> None:
        if not self.started:
            return
        r = subprocess.run(
            ["bash", str(self.script), "stop", str(self.rundir)],
            capture_output=True,
            text=True,
            check=False,
            timeout=60,
        )
        log("start_px4_sih.sh stop: " + (r.stdout.strip().replace("\n", "; ") or "nothing"))
        self.started = False


# --- MAVLink link ------------------------------------------------------------------------------


@dataclass
class Sent:
    t: list[float] = field(default_factory=list)
    vel: list[tuple[float, float, float]] = field(default_factory=list)
    acc: list[tuple[float, float, float]] = field(default_factory=list)


class Link:
    """One MAVLink connection to the vehicle, polled (no threads)."""

    def __init__(self, url: str, sysid: int, autopilot: str) -> None:
        self.autopilot = autopilot
        self.sysid = sysid
        self.conn = mavutil.mavlink_connection(
            url, source_system=245, source_component=190, dialect="ardupilotmega"
        )
        self.lpos: list[tuple[float, int, float, float, float, float, float, float]] = []
        self.sent = Sent()
        self.custom_mode = -1
        self.armed = False
        self.hb_seen = 0
        self.acks: dict[int, tuple[int, float]] = {}
        self.origin: Any = None
        self.home: Any = None
        self.landed_state = 0
        self.params: dict[str, tuple[float, int]] = {}
        self.param_count = -1
        self.version: Any = None
        self.statustexts: list[tuple[float, str]] = []
        self.stream: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
        self._next_stream = 0.0
        self._next_hb = 0.0

    # polling

    def pump(self) -> None:
        now = time.monotonic()
        if now >= self._next_hb:
            self.conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            self._next_hb = now + 1.0
        if self.stream is not None and now >= self._next_stream:
            self.send_setpoint(*self.stream)
            self._next_stream = max(self._next_stream + 1.0 / rt.SETPOINT_HZ, now - 0.02)
        while True:
            m = self.conn.recv_msg()
            if m is None:
                break
            self._handle(m, time.monotonic())

    def _handle(self, m: Any, t: float) -> None:
        typ = m.get_type()
        if typ == "BAD_DATA" or m.get_srcSystem() != self.sysid:
            return
        if typ == "LOCAL_POSITION_NED":
            self.lpos.append((t, int(m.time_boot_ms), m.x, m.y, m.z, m.vx, m.vy, m.vz))
        elif typ == "HEARTBEAT":
            if m.get_srcComponent() == 1 and m.type != mav.MAV_TYPE_GCS:
                self.custom_mode = int(m.custom_mode)
                self.armed = bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
                self.hb_seen += 1
        elif typ == "COMMAND_ACK":
            self.acks[int(m.command)] = (int(m.result), t)
        elif typ == "STATUSTEXT":
            text = m.text if isinstance(m.text, str) else m.text.decode(errors="replace")
            self.statustexts.append((t, text))
            log(f"  {self.autopilot}: {text}")
        elif typ == "GPS_GLOBAL_ORIGIN":
            self.origin = m
        elif typ == "HOME_POSITION":
            self.home = m
        elif typ == "EXTENDED_SYS_STATE":
            self.landed_state = int(m.landed_state)
        elif typ == "PARAM_VALUE":
            pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
            self.params[pid.rstrip("\x00")] = (float(m.param_value), int(m.param_type))
            self.param_count = int(m.param_count)
        elif typ == "AUTOPILOT_VERSION":
            self.version = m

    def wait(self, seconds: float, until: Callable[[], bool] | None = None) -> bool:
        deadline = time.monotonic() + seconds
        while True:
            self.pump()
            if until is not None and until():
                return True
            now = time.monotonic()
            if now >= deadline:
                return False
            time.sleep(min(0.002, deadline - now))

    # commands

    def command(self, cmd: int, *params: float, timeout: float = 2.0, retries: int = 3) -> int:
        p = [*params, *([0.0] * (7 - len(params)))]
        for attempt in range(retries):
            self.acks.pop(cmd, None)
            self.conn.mav.command_long_send(self.sysid, 1, cmd, attempt, *p)
            if self.wait(timeout, lambda: cmd in self.acks):
                return self.acks[cmd][0]
        return -1

    def set_interval(self, msg_id: int, hz: float) -> int:
        return self.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)

    def request_message(self, msg_id: int) -> int:
        return self.command(mav.MAV_CMD_REQUEST_MESSAGE, msg_id, retries=1)

    def send_setpoint(self, vel: Sequence[float], acc: Sequence[float]) -> float:
        t = time.monotonic()
        self.conn.mav.set_position_target_local_ned_send(
            int(t * 1000) & 0xFFFFFFFF,
            self.sysid,
            1,
            rt.FRAME_LOCAL_NED,
            rt.TYPE_MASK_VEL_ACC,
            0.0,
            0.0,
            0.0,
            float(vel[0]),
            float(vel[1]),
            float(vel[2]),
            float(acc[0]),
            float(acc[1]),
            float(acc[2]),
            0.0,
            0.0,
        )
        self.sent.t.append(t)
        self.sent.vel.append((float(vel[0]), float(vel[1]), float(vel[2])))
        self.sent.acc.append((float(acc[0]), float(acc[1]), float(acc[2])))
        return t

    def hold_stream(self, on: bool) -> None:
        self.stream = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)) if on else None
        self._next_stream = time.monotonic()

    # parameters

    def read_param(self, name: str, timeout: float = 1.0) -> float | None:
        for _ in range(3):
            self.params.pop(name, None)
            self.conn.mav.param_request_read_send(self.sysid, 1, name.encode(), -1)
            if self.wait(timeout, lambda: name in self.params):
                return self.decode_param(*self.params[name])
        return None

    def decode_param(self, value: float, ptype: int) -> float:
        if self.autopilot == "px4" and ptype in (
            mav.MAV_PARAM_TYPE_INT32,
            mav.MAV_PARAM_TYPE_UINT8,
            mav.MAV_PARAM_TYPE_INT8,
            mav.MAV_PARAM_TYPE_INT16,
            mav.MAV_PARAM_TYPE_UINT16,
            mav.MAV_PARAM_TYPE_UINT32,
        ):
            return float(struct.unpack("<i", struct.pack("<f", value))[0])
        return round(float(value), 6)

    def set_param_float(self, name: str, value: float) -> bool:
        for _ in range(3):
            self.params.pop(name, None)
            self.conn.mav.param_set_send(
                self.sysid, 1, name.encode(), value, mav.MAV_PARAM_TYPE_REAL32
            )
            if self.wait(1.0, lambda: name in self.params):
                return abs(self.params[name][0] - value) < 1e-4
        return False

    # state

    def last_pos(self) -> tuple[float, float, float] | None:
        if not self.lpos:
            return None
        s = self.lpos[-1]
        return s[2], s[3], s[4]

    def alt(self) -> float:
        p = self.last_pos()
        return -p[2] if p is not None else math.nan

    def px4_mode(self) -> tuple[int, int]:
        return (self.custom_mode >> 16) & 0xFF, (self.custom_mode >> 24) & 0xFF


# --- the flight ---------------------------------------------------------------------------------


@dataclass
class Segment:
    case: str
    t0: float  # host monotonic time of the segment start
    t_end: float
    preroll: float
    with_setpoints: bool
    extra: dict[str, Any] = field(default_factory=dict)


class Recorder:
    def __init__(self, link: Link, autopilot: str, out: Path, meta: dict[str, Any]) -> None:
        self.link, self.autopilot, self.out, self.base_meta = link, autopilot, out, meta
        self.params: dict[str, float | None] = {}
        self.firmware = "unknown"
        self.summary: dict[str, dict[str, Any]] = {}
        self.timeline: dict[str, float] = {}
        self.t_launch = time.monotonic()

    # readiness

    def wait_ready(self) -> None:
        ln = self.link
        log("waiting for heartbeat")
        if not ln.wait(60, lambda: ln.hb_seen > 0):
            raise RuntimeError("no heartbeat from the vehicle")
        self.timeline["heartbeat_s"] = time.monotonic() - self.t_launch
        rates = {
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: LPOS_HZ,
            mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
            mav.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
            mav.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
        }
        if self.autopilot == "arducopter":
            rates |= {
                mav.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
                mav.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
                mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
                mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT: 1.0,
            }
        for msg_id, hz in rates.items():
            r = ln.set_interval(msg_id, hz)
            if r != mav.MAV_RESULT_ACCEPTED:
                log(f"SET_MESSAGE_INTERVAL {msg_id}: result {r}")
        ln.request_message(mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        if self.autopilot == "arducopter":
            ln.conn.mav.param_request_list_send(ln.sysid, 1)
        log("waiting for the EKF origin (GPS_GLOBAL_ORIGIN) and LOCAL_POSITION_NED")
        deadline = time.monotonic() + 180
        while ln.origin is None or not ln.lpos:
            if time.monotonic() > deadline:
                raise RuntimeError("no EKF origin after 180 s")
            ln.request_message(mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
            ln.wait(2.0, lambda: ln.origin is not None and bool(ln.lpos))
            if ln.origin is not None:
                self.timeline.setdefault("gps_global_origin_s", time.monotonic() - self.t_launch)
            if ln.lpos:
                self.timeline.setdefault("first_lpos_s", time.monotonic() - self.t_launch)
            text = next((s for _, s in ln.statustexts if "origin set" in s), None)
            if text is not None:
                self.timeline.setdefault("origin_statustext_s", time.monotonic() - self.t_launch)
        self.timeline["origin_s"] = time.monotonic() - self.t_launch
        log(
            f"origin {ln.origin.latitude * 1e-7:.7f},{ln.origin.longitude * 1e-7:.7f},"
            f"{ln.origin.altitude * 1e-3:.2f} after {self.timeline['origin_s']:.1f} s"
        )
        self.read_params()
        self.firmware = self.firmware_string()
        log(f"firmware: {self.firmware}")

    def firmware_string(self) -> str:
        ln = self.link
        for _ in range(3):
            if ln.version is not None:
                break
            ln.request_message(mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            ln.wait(1.0, lambda: ln.version is not None)
        banner = next((s for _, s in ln.statustexts if s.startswith("ArduCopter V")), None)
        if ln.version is None:
            return banner or "unknown"
        v = int(ln.version.flight_sw_version)
        kind = {0: "dev", 64: "alpha", 128: "beta", 192: "rc", 255: "official"}.get(
            v & 0xFF, str(v & 0xFF)
        )
        raw = bytes(int(b) & 0xFF for b in ln.version.flight_custom_version)
        if all(32 <= b < 127 for b in raw):
            git = raw.decode()
        else:
            git = f"{int.from_bytes(raw, 'little'):016x}"
        name = "ArduCopter" if self.autopilot == "arducopter" else "PX4"
        text = f"{name} {v >> 24 & 0xFF}.{v >> 16 & 0xFF}.{v >> 8 & 0xFF} ({kind}) git {git}"
        return f"{text} [{banner}]" if banner else text

    def read_params(self) -> None:
        ln = self.link
        if self.autopilot == "arducopter":
            ln.wait(60, lambda: 0 < ln.param_count <= len(ln.params))
            log(f"received {len(ln.params)}/{ln.param_count} parameters")
            names = list(rt.ARDUCOPTER_PARAMS)
            names += sorted(
                n
                for n in ln.params
                if n.startswith(rt.ARDUCOPTER_PARAM_PREFIXES) and n not in names
            )
            names += [
                n
                for n in (
                    "LAND_SPEED",
                    "LAND_SPEED_HIGH",
                    "LAND_ALT_LOW",
                    "ATC_ACCEL_P_MAX",
                    "ATC_ACCEL_R_MAX",
                    "ATC_INPUT_TC",
                    "SCHED_LOOP_RATE",
                )
                if n in ln.params
            ]
            for n in names:
                if n in ln.params:
                    self.params[n] = ln.decode_param(*ln.params[n])
                else:
                    self.params[n] = ln.read_param(n, timeout=0.5)
        else:
            for n in (
                *rt.PX4_PARAMS,
                "MPC_LAND_SPEED",
                "MPC_Z_VEL_MAX_UP",
                "MPC_Z_VEL_MAX_DN",
                "MPC_XY_CRUISE",
                "MPC_POS_MODE",
                "COM_OBL_RC_ACT",
                "MPC_Z_P",
                "MPC_Z_VEL_I_ACC",
                "MPC_Z_VEL_D_ACC",
                "MPC_THR_HOVER",
                "MPC_TILTMAX_LND",
                "NAV_ACC_RAD",
                "MPC_YAWRAUTO_MAX",
                "SIH_LOOP_PERIOD",
            ):
                self.params[n] = ln.read_param(n)
        missing = [n for n, v in self.params.items() if v is None]
        log(f"parameters: {len(self.params)} read" + (f", missing {missing}" if missing else ""))

    # modes

    def set_mode(self, which: str) -> None:
        ln = self.link
        if self.autopilot == "arducopter":
            cm = {"guided": AC_GUIDED, "land": AC_LAND}[which]
            for _ in range(5):
                ln.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, cm)
                if ln.wait(2.0, lambda: ln.custom_mode == cm):
                    return
        else:
            main, sub = {
                "loiter": (PX4_MAIN_AUTO, PX4_SUB_LOITER),
                "offboard": (PX4_MAIN_OFFBOARD, 0),
                "land": (PX4_MAIN_AUTO, PX4_SUB_LAND),
            }[which]
            for _ in range(5):
                ln.command(
                    mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub
                )
                if ln.wait(2.0, lambda: ln.px4_mode() == (main, sub)):
                    return
        raise RuntimeError(f"mode {which} not entered (custom_mode {ln.custom_mode:#x})")

    # flight

    def arm_and_takeoff(self) -> None:
        ln = self.link
        if self.autopilot == "px4":
            if not ln.set_param_float("MIS_TAKEOFF_ALT", rt.TAKEOFF_ALT_M):
                raise RuntimeError("could not set MIS_TAKEOFF_ALT")
            self.params["MIS_TAKEOFF_ALT"] = rt.TAKEOFF_ALT_M
        log("arming")
        deadline = time.monotonic() + 180
        while True:
            if self.autopilot == "arducopter":
                self.set_mode("guided")
            r = ln.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
            if r == mav.MAV_RESULT_ACCEPTED and ln.wait(3.0, lambda: ln.armed):
                break
            if time.monotonic() > deadline:
                raise RuntimeError("not armable after 180 s")
            ln.wait(2.0)
        self.timeline["armed_s"] = time.monotonic() - self.t_launch
        log(f"armed after {self.timeline['armed_s']:.1f} s; takeoff to {rt.TAKEOFF_ALT_M} m")
        t0 = time.monotonic()
        nan = math.nan
        if self.autopilot == "arducopter":
            r = ln.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, rt.TAKEOFF_ALT_M)
        else:
            r = ln.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan, nan)
        if r != mav.MAV_RESULT_ACCEPTED:
            raise RuntimeError(f"takeoff refused: {r}")
        target = rt.TAKEOFF_ALT_M
        reached = ln.wait(rt.TAKEOFF_MAX_S - 6.0, lambda: ln.alt() >= target - 0.3)
        if not reached:
            raise RuntimeError(f"takeoff: altitude {ln.alt():.2f} m after {rt.TAKEOFF_MAX_S} s")
        ln.wait(5.0)  # settle; part of the takeoff trace
        self.finish(Segment("takeoff", t0, time.monotonic(), 1.0, False))

    def hover(self) -> None:
        ln = self.link
        if self.autopilot == "px4" and ln.px4_mode() != (PX4_MAIN_AUTO, PX4_SUB_LOITER):
            self.set_mode("loiter")
            ln.wait(3.0)
        t0 = time.monotonic()
        ln.wait(rt.HOVER_DURATION_S)
        self.finish(Segment("hover", t0, t0 + rt.HOVER_DURATION_S, 0.0, False))

    def fly_profile(self, case: str) -> None:
        ln = self.link
        ts, vel, acc = rt.sampled_profile(case)
        ln.hold_stream(True)
        if self.autopilot == "px4":
            ln.wait(1.0)  # offboard needs a setpoint stream before the switch
            self.set_mode("offboard")
        ln.wait(PREROLL_S)
        ln.hold_stream(False)
        t0 = time.monotonic() + 0.001
        for k in range(ts.size):
            target = t0 + float(ts[k])
            ln.wait(target - time.monotonic())
            ln.send_setpoint(vel[k], acc[k])
            if k == 0:
                t0 = ln.sent.t[-1]
        t_end = t0 + rt.duration_s(case)
        # the last setpoint (zero) stays in force to the end of the segment; keep it fresh
        while time.monotonic() < t_end:
            nxt = ln.sent.t[-1] + 1.0 / rt.SETPOINT_HZ
            ln.wait(min(nxt, t_end) - time.monotonic())
            if time.monotonic() < t_end:
                ln.send_setpoint(vel[-1], acc[-1])
        ln.hold_stream(True)
        ln.wait(0.3)
        self.finish(Segment(case, t0, t_end, PREROLL_S, True))
        if self.autopilot == "px4":
            self.set_mode("loiter")
            ln.hold_stream(False)
        ln.wait(HOLD_BETWEEN_S)
        ln.hold_stream(False)

    def land(self, timeout: float = 90.0) -> None:
        ln = self.link
        ln.hold_stream(False)
        if not ln.armed:
            return
        log("landing")
        try:
            self.set_mode("land")
        except RuntimeError as e:
            log(f"land mode: {e}; sending MAV_CMD_NAV_LAND")
            ln.command(mav.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
        if ln.wait(timeout, lambda: not ln.armed):
            log("landed and disarmed")
        else:
            log(f"still armed after {timeout} s (alt {ln.alt():.2f} m)")

    # post-processing

    def finish(self, seg: Segment) -> None:
        ln = self.link
        lp = np.array([s for s in ln.lpos if seg.t0 - seg.preroll - 3.0 <= s[0] <= seg.t_end + 3.0])
        if lp.shape[0] < 20:
            raise RuntimeError(f"{seg.case}: only {lp.shape[0]} LOCAL_POSITION_NED samples")
        host, veh = lp[:, 0], lp[:, 1] * 1e-3
        # vehicle clock from host time: lower envelope of (host - vehicle) over a moving 2 s
        # window (the least-delayed samples), so a drifting or stalling SITL clock is followed
        off = host - veh
        n = off.size
        w = max(1, int(LPOS_HZ))
        env = np.array([off[max(0, i - w) : i + w + 1].min() for i in range(n)])
        host_of_veh = veh + env

        def to_veh(h: F64) -> F64:
            return np.asarray(h - np.interp(h, host_of_veh, env), dtype=np.float64)

        veh0 = float(to_veh(np.array([seg.t0]))[0])
        dur = seg.t_end - seg.t0
        t_rel = veh - veh0
        keep = (t_rel >= -seg.preroll - 1e-9) & (t_rel <= dur + 1e-9)
        t_s = t_rel[keep]
        pos_abs = lp[:, 2:5]
        p0 = np.array([np.interp(0.0, t_rel, pos_abs[:, j]) for j in range(3)])
        pos = pos_abs[keep] - p0
        vel = lp[keep, 5:8]
        sp_v = np.full((t_s.size, 3), np.nan)
        sp_a = np.full((t_s.size, 3), np.nan)
        if seg.with_setpoints:
            st = np.array(ln.sent.t)
            sel = (st >= seg.t0 - seg.preroll - 0.2) & (st <= seg.t_end + 1e-6)
            st_rel = to_veh(st[sel]) - veh0
            sv = np.array(ln.sent.vel)[sel]
            sa = np.array(ln.sent.acc)[sel]
            idx = np.searchsorted(st_rel, t_s, side="right") - 1
            ok = idx >= 0
            sp_v[ok] = sv[idx[ok]]
            sp_a[ok] = sa[idx[ok]]
            seg.extra["setpoints_sent"] = int(np.count_nonzero(st_rel >= -1e-9))
        latency = float(np.median(off - env)) * 1e3
        drift_ppm = float(np.polyfit(veh, off, 1)[0]) * 1e6 if n > 2 else 0.0
        rate = float((t_s.size - 1) / (t_s[-1] - t_s[0])) if t_s.size > 1 else 0.0
        metrics = compute_metrics(seg.case, t_s, sp_v, pos, vel)
        self.summary[seg.case] = metrics
        meta: dict[str, Any] = {
            "autopilot": self.autopilot,
            "firmware": self.firmware,
            "case": seg.case,
            "description": CASE_NOTES[seg.case],
            "setpoint_hz": rt.SETPOINT_HZ,
            "frame": "MAV_FRAME_LOCAL_NED",
            "type_mask": rt.TYPE_MASK_VEL_ACC if seg.with_setpoints else None,
            "duration_s": round(dur, 3),
            "preroll_s": seg.preroll,
            "t0_time_boot_ms": round(veh0 * 1e3, 1),
            "start_position_ned": [round(float(v), 3) for v in p0],
            "lpos_rate_hz": round(rate, 2),
            "clock": {
                "host_recv_latency_median_ms": round(latency, 2),
                "vehicle_vs_host_drift_ppm": round(drift_ppm, 1),
            },
            "metrics": metrics,
            **self.base_meta,
            **seg.extra,
            "params": self.params,
        }
        self.write(seg.case, meta, t_s, sp_v, sp_a, pos, vel)
        log(f"{seg.case}: {format_metrics(seg.case, metrics)}")

    def write(
        self, case: str, meta: dict[str, Any], t_s: F64, sp_v: F64, sp_a: F64, pos: F64, vel: F64
    ) -> None:
        folder = self.out / self.autopilot
        folder.mkdir(parents=True, exist_ok=True)
        table = np.column_stack([t_s, sp_v, sp_a, pos, vel])
        lines = [rt.format_trace_header(meta)]
        for row in table:
            lines.append(
                ",".join(
                    "nan" if math.isnan(v) else f"{v:.3f}".replace("-0.000", "0.000") for v in row
                )
                + "\n"
            )
        path = folder / f"{case}.csv"
        path.write_text("".join(lines), encoding="utf-8")
        log(f"wrote {path} ({path.stat().st_size / 1024:.0f} KB, {table.shape[0]} rows)")


# --- numbers ------------------------------------------------------------------------------------


def _r(x: float, nd: int = 3) -> float | None:
    return None if not math.isfinite(x) else round(float(x), nd)


def compute_metrics(case: str, t: F64, sp_v: F64, pos: F64, vel: F64) -> dict[str, Any]:
    m: dict[str, Any] = {"samples": int(t.size)}
    if case == "hover":
        d = pos - pos.mean(axis=0)
        m["std_ned_m"] = [_r(v) for v in d.std(axis=0)]
        m["max_horiz_m"] = _r(float(np.hypot(d[:, 0], d[:, 1]).max()))
        m["max_3d_m"] = _r(float(np.linalg.norm(d, axis=1).max()))
        m["max_vert_m"] = _r(float(np.abs(d[:, 2]).max()))
        m["vel_std_ned"] = [_r(v) for v in vel.std(axis=0)]
        return m
    if case == "takeoff":
        alt = -pos[:, 2]
        up = -vel[:, 2]

        def cross(h: float) -> float:
            i = np.nonzero(alt >= h)[0]
            return float(t[i[0]]) if i.size else math.nan

        t2, t8 = cross(2.0), cross(8.0)
        m["climb_speed_2_8m_mps"] = _r(6.0 / (t8 - t2))
        m["climb_speed_max_mps"] = _r(float(up.max()))
        m["t_leave_ground_s"] = _r(cross(0.2))
        m["t_95pct_s"] = _r(cross(0.95 * rt.TAKEOFF_ALT_M))
        m["alt_max_m"] = _r(float(alt.max()))
        m["alt_final_m"] = _r(float(alt[t >= t[-1] - 2.0].mean()))
        m["horiz_drift_max_m"] = _r(float(np.hypot(pos[:, 0], pos[:, 1]).max()))
        return m
    act = (t >= 0.0) & np.isfinite(sp_v[:, 0])
    err = np.linalg.norm(vel[act] - sp_v[act], axis=1)
    m["vel_err_median_mps"] = _r(float(np.median(err)))
    m["vel_err_p95_mps"] = _r(float(np.percentile(err, 95)))
    m["vel_err_max_mps"] = _r(float(err.max()))
    # lag: shift of the setpoint that best explains the measured velocity
    ta, va, sa = t[act], vel[act], sp_v[act]
    grid = np.arange(0.0, ta[-1], 0.02)
    vm = np.column_stack([np.interp(grid, ta, va[:, j]) for j in range(3)])
    best = (math.inf, 0.0)
    for lag in np.arange(0.0, 3.0001, 0.02):
        tq = grid - lag
        i = np.searchsorted(ta, tq, side="right") - 1
        s = np.where((i >= 0)[:, None], sa[np.clip(i, 0, None)], 0.0)
        rms = float(np.sqrt(np.mean(np.sum((vm - s) ** 2, axis=1))))
        if rms < best[0]:
            best = (rms, float(lag))
    m["lag_s"] = _r(best[1], 2)
    m["rms_err_at_lag_mps"] = _r(best[0])
    m["rms_err_no_lag_mps"] = _r(float(np.sqrt(np.mean(err**2))))
    # where the vehicle ended vs the integral of the setpoints (pull-back to an integrated
    # position target shows as ~0; a pure velocity loop leaves the lag's distance)
    dtt = np.diff(np.append(ta, ta[-1]))
    integ = (sa * dtt[:, None]).sum(axis=0)
    m["integrated_sp_end_ned_m"] = [_r(v, 2) for v in integ]
    m["end_pos_ned_m"] = [_r(v, 2) for v in pos[-1]]
    m["end_pos_minus_integrated_m"] = _r(float(np.linalg.norm(pos[-1] - integ)), 2)
    spd_sp = np.linalg.norm(sa, axis=1).max()
    m["peak_speed_mps"] = _r(float(np.linalg.norm(va, axis=1).max()))
    m["peak_sp_speed_mps"] = _r(float(spd_sp))
    if case == "circle":
        core = (ta >= 3.0) & (ta < rt.CIRCLE_T_END)
        sp_h = np.linalg.norm(va[core, :2], axis=1)
        m["circle_speed_mean_mps"] = _r(float(sp_h.mean()))
        # radius from the measured path (least-squares circle fit)
        p = np.column_stack([np.interp(ta[core], t, pos[:, j]) for j in range(2)])
        a_mat = np.column_stack([2 * p, np.ones(len(p))])
        sol = np.linalg.lstsq(a_mat, (p**2).sum(axis=1), rcond=None)[0]
        m["circle_radius_m"] = _r(float(math.sqrt(sol[2] + sol[0] ** 2 + sol[1] ** 2)), 2)
    return m


def format_metrics(case: str, m: dict[str, Any]) -> str:
    if case == "hover":
        return (
            f"wander std N/E/D {m['std_ned_m']} m, max horiz {m['max_horiz_m']} m, "
            f"max vert {m['max_vert_m']} m, max 3D {m['max_3d_m']} m"
        )
    if case == "takeoff":
        return (
            f"climb {m['climb_speed_2_8m_mps']} m/s (2-8 m), max {m['climb_speed_max_mps']} "
            f"m/s, leaves ground {m['t_leave_ground_s']} s, 95% at {m['t_95pct_s']} s, "
            f"max alt {m['alt_max_m']} m, final {m['alt_final_m']} m"
        )
    s = (
        f"vel err median {m['vel_err_median_mps']} p95 {m['vel_err_p95_mps']} m/s, lag "
        f"{m['lag_s']} s (rms {m['rms_err_no_lag_mps']} -> {m['rms_err_at_lag_mps']}), peak "
        f"{m['peak_speed_mps']}/{m['peak_sp_speed_mps']} m/s, end-integrated "
        f"{m['end_pos_minus_integrated_m']} m"
    )
    if case == "circle":
        s += f", speed {m['circle_speed_mean_mps']} m/s, radius {m['circle_radius_m']} m"
    return s


# --- main ---------------------------------------------------------------------------------------


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--autopilot", choices=("arducopter", "px4"), required=True)
    p.add_argument(
        "--arducopter-dir",
        type=Path,
        default=os.environ.get("IAPF_ARDUCOPTER_SITL") or None,
        help="folder with the arducopter binary (+copter.parm, stop_arducopter.sh), "
        "or the binary [env IAPF_ARDUCOPTER_SITL]",
    )
    p.add_argument(
        "--px4-dir",
        type=Path,
        default=os.environ.get("IAPF_PX4_SITL") or None,
        help="folder with start_px4_sih.sh (and the build) [env IAPF_PX4_SITL]",
    )
    p.add_argument(
        "--px4-build-dir",
        type=Path,
        default=None,
        help="PX4 build dir with bin/px4 and etc/ [default: --px4-dir]",
    )
    p.add_argument("--out", type=Path, default=Path("tests/data/sitl"))
    p.add_argument("--instance", type=int, default=None, help="SITL instance [arducopter 7, px4 8]")
    p.add_argument(
        "--rundir", type=Path, default=None, help="SITL run dir [/tmp/rec-arducopter, /tmp/rec-px4]"
    )
    p.add_argument("--home", default=None, help="lat,lon,alt[,heading] [per autopilot]")
    p.add_argument(
        "--cases",
        default=",".join(rt.PROFILES),
        help="profiles to fly after takeoff and hover (comma separated)",
    )
    p.add_argument(
        "--keep-params",
        action="store_true",
        help="keep parameters saved in the run dir by an earlier run",
    )
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    a = parse_args(argv)
    cases = [c for c in a.cases.split(",") if c]
    bad = [c for c in cases if c not in rt.PROFILES]
    if bad:
        raise SystemExit(f"unknown cases {bad}; known {list(rt.PROFILES)}")
    home = a.home or HOMES[a.autopilot]
    sitl: ArduCopterSitl | Px4Sitl
    if a.autopilot == "arducopter":
        if a.arducopter_dir is None:
            raise SystemExit("give --arducopter-dir or IAPF_ARDUCOPTER_SITL")
        inst = 7 if a.instance is None else a.instance
        sitl = ArduCopterSitl(
            a.arducopter_dir, inst, home, a.rundir or Path("/tmp/rec-arducopter"), not a.keep_params
        )
    else:
        if a.px4_dir is None:
            raise SystemExit("give --px4-dir or IAPF_PX4_SITL")
        inst = 8 if a.instance is None else a.instance
        sitl = Px4Sitl(
            a.px4_dir,
            a.px4_build_dir,
            inst,
            home,
            a.rundir or Path("/tmp/rec-px4"),
            not a.keep_params,
        )

    def on_term(signum: int, frame: object) -> None:
        raise Stop(f"signal {signum}")

    signal.signal(signal.SIGTERM, on_term)
    meta = {
        "recorded_utc": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "home": home,
        "instance": inst,
        "sysid": sitl.sysid,
        "recorder": "benchmarks/record_sitl_traces.py",
    }
    rec: Recorder | None = None
    link: Link | None = None
    rc = 0
    t_start = time.monotonic()
    try:
        sitl.start()
        link = Link(sitl.url, sitl.sysid, a.autopilot)
        rec = Recorder(link, a.autopilot, a.out, meta)
        rec.t_launch = t_start
        rec.wait_ready()
        rec.arm_and_takeoff()
        rec.hover()
        for case in cases:
            log(f"profile {case} ({rt.duration_s(case):.1f} s)")
            rec.fly_profile(case)
        rec.land()
    except (KeyboardInterrupt, Stop) as e:
        log(f"interrupted ({e or 'Ctrl-C'}); stopping SITL")
        rc = 130
    except Exception as e:
        log(f"error: {type(e).__name__}: {e}")
        rc = 1
        if rec is not None and link is not None:
            try:
                rec.land(timeout=60.0)
            except Exception as e2:  # best effort only
                log(f"landing after error failed: {e2}")
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # do not leave SITL running half-stopped
        try:
            if link is not None:
                link.conn.close()
        finally:
            sitl.stop()
            signal.signal(signal.SIGINT, signal.default_int_handler)
    if rec is not None and rec.summary:
        out = a.out / a.autopilot / "summary.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(
            json.dumps(
                {
                    "firmware": rec.firmware,
                    "timeline_s": {k: round(v, 1) for k, v in rec.timeline.items()},
                    "cases": rec.summary,
                },
                indent=1,
                sort_keys=True,
            )
            + "\n"
        )
        print(f"\n=== {a.autopilot} ({rec.firmware}) ===")
        print("timeline: " + ", ".join(f"{k} {v:.1f}" for k, v in rec.timeline.items()))
        for case, m in rec.summary.items():
            print(f"{case:8s} {format_metrics(case, m)}")
    return rc


if __name__ == "__main__":
    sys.exit(main())
