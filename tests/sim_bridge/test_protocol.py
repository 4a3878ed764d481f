"""Pure protocol tests: type_mask and frame rules of both personalities, addressing, COMMAND_INT."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pymap3d
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from sim_bridge.config import from_args, parser
from sim_bridge.server import Emulator
from sim_bridge.vehicle import Mode

M = mav
ENC = mav.MAVLink(None, srcSystem=255, srcComponent=190)


def _emu(autopilot: str = "px4") -> Emulator:
    cfg = from_args(
        parser().parse_args(["--autopilot", autopilot, "--boot-s", "0", "--fidelity", "ideal"])
    )
    emu = Emulator(cfg)
    emu.advance(0.1)
    return emu


def _wire(msg: Any) -> Any:
    """Through the real codec: pack, then decode, like a datagram would be."""
    dec = mav.MAVLink(None)
    out = dec.parse_buffer(bytes(msg.pack(ENC)))
    assert out is not None and len(out) == 1
    return out[0]


def _handle(emu: Emulator, msg: Any) -> list[Any]:
    return emu.links[0].handle(_wire(msg), emu.now_s, emu.snapshot)


def _sp(
    mask: int,
    frame: int = 1,
    pos=(1.0, 2.0, -3.0),
    vel=(0.5, -0.5, 0.25),
    acc=(0.1, 0.2, 0.3),
    yaw=0.7,
    target=1,
) -> Any:  # noqa: E501
    return ENC.set_position_target_local_ned_encode(
        0, target, 1, frame, mask, *pos, *vel, *acc, yaw, 0.1
    )


def test_px4_vel_acc_mask_3079_and_mavsdk_velocity_mask() -> None:
    emu = _emu()
    _handle(emu, _sp(3079))
    sp = emu.links[0].vehicle.setpoint
    assert sp is not None
    assert np.isnan(sp.pos).all()
    assert sp.vel.tolist() == pytest.approx([0.5, -0.5, 0.25])
    assert sp.acc.tolist() == pytest.approx([0.1, 0.2, 0.3])
    assert math.isnan(sp.yaw) and math.isnan(sp.yaw_rate)
    # MAVSDK Offboard.set_velocity_ned: velocity + yaw, everything else ignored.
    mask = 0x1 | 0x2 | 0x4 | 0x40 | 0x80 | 0x100 | 0x800
    _handle(emu, _sp(mask))
    sp = emu.links[0].vehicle.setpoint
    assert sp is not None and np.isnan(sp.pos).all() and not sp.acc.any()
    assert sp.yaw == pytest.approx(0.7) and math.isnan(sp.yaw_rate)


def test_single_axis_ignore_px4_per_axis_ardupilot_whole_group() -> None:
    mask = 0x7 | 0x20 | 0x1C0 | 0xC00  # position ignored, vz ignored, acc ignored
    px4 = _emu("px4")
    _handle(px4, _sp(mask))
    sp = px4.links[0].vehicle.setpoint
    assert sp is not None and sp.vel[:2].tolist() == [0.5, -0.5] and math.isnan(sp.vel[2])
    ardu = _emu("ardupilot")
    v = ardu.links[0].vehicle
    v.set_mode(1.0, Mode.GUIDED)
    v.arm(1.0)
    v.takeoff(1.0, 5.0)
    ardu.advance(12.0)
    assert not v.on_ground
    _handle(ardu, _sp(mask))
    assert v.setpoint is not None and v.setpoint.vel.tolist() == pytest.approx([0.5, -0.5, 0.25])


def test_body_and_offset_frames() -> None:
    emu = _emu()
    link = emu.links[0]
    emu.phys.yaw[0] = math.pi / 2  # facing east
    here = link.vehicle.pos.copy()
    _handle(
        emu, _sp(0xC00, frame=M.MAV_FRAME_BODY_NED, pos=(1, 2, -3), vel=(1, 0, 0), acc=(0, 0, 0))
    )
    sp = link.vehicle.setpoint
    assert sp is not None and sp.vel.tolist() == pytest.approx([0.0, 1.0, 0.0], abs=1e-9)
    assert sp.pos.tolist() == pytest.approx([1, 2, -3])  # BODY_NED positions are LOCAL_NED
    _handle(emu, _sp(0xDF8, frame=M.MAV_FRAME_LOCAL_OFFSET_NED, pos=(1, 2, -3)))
    sp = link.vehicle.setpoint
    assert sp is not None and sp.pos.tolist() == pytest.approx((here + [1, 2, -3]).tolist())
    _handle(emu, _sp(0xDF8, frame=M.MAV_FRAME_BODY_OFFSET_NED, pos=(1, 0, 0)))
    sp = link.vehicle.setpoint
    assert sp is not None and sp.pos.tolist() == pytest.approx((here + [0, 1, 0]).tolist())
    rejected = link.counters.setpoints_rejected
    _handle(emu, _sp(3079, frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT))
    assert link.counters.setpoints_rejected == rejected + 1


def test_force_setpoints_and_foreign_targets_are_dropped() -> None:
    emu = _emu()
    link = emu.links[0]
    _handle(emu, _sp(0x7 | 0x38 | 0x200))  # accelerations as forces
    assert link.vehicle.setpoint is None
    _handle(emu, _sp(3079, target=2))
    assert link.vehicle.setpoint is None and link.counters.other_system == 1
    cam = ENC.command_long_encode(1, 100, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
    assert _handle(emu, cam) == [] and link.counters.other_component == 1


def test_command_int_reposition_goes_to_the_geodetic_point() -> None:
    emu = _emu()
    link, v = emu.links[0], emu.links[0].vehicle
    v.arm(0.1)
    v.takeoff(0.1, 5.0)
    emu.advance(10.0)
    lat, lon, alt = pymap3d.ned2geodetic(10.0, -5.0, -8.0, *link.home_geodetic())
    cmd = ENC.command_int_encode(
        1,
        1,
        M.MAV_FRAME_GLOBAL,
        M.MAV_CMD_DO_REPOSITION,
        0,
        0,
        -1,
        1,
        0,
        math.nan,
        int(round(lat * 1e7)),
        int(round(lon * 1e7)),
        alt,
    )
    (ack,) = _handle(emu, cmd)
    assert (ack.command, ack.result, ack.target_system, ack.target_component) == (192, 0, 255, 190)
    emu.advance(40.0)
    here = v.pos - v.home_ned
    assert here.tolist() == pytest.approx([10.0, -5.0, -8.0], abs=0.05)


def test_non_finite_setpoint_fields_are_not_given_and_never_reach_the_physics() -> None:
    emu = _emu()
    link = emu.links[0]
    inf = math.inf
    _handle(
        emu,
        _sp(0xC00 & ~0xC00, pos=(inf, 1.0, -2.0), vel=(inf, -inf, 0.5), acc=(inf, 0, 0), yaw=inf),
    )
    sp = link.vehicle.setpoint
    assert sp is not None
    assert math.isnan(sp.pos[0]) and sp.pos[1] == 1.0
    assert math.isnan(sp.vel[0]) and math.isnan(sp.vel[1]) and sp.vel[2] == 0.5
    assert sp.acc.tolist() == [0.0, 0.0, 0.0] and math.isnan(sp.yaw)
    v = link.vehicle
    v.arm(0.1)
    v.takeoff(0.1, 3.0)
    emu.advance(8.0)
    for k in range(7):  # a 1.2 s stream, then OFFBOARD
        emu.advance(8.0 + 0.2 * k)
        _handle(emu, _sp(3079, vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0)))
    assert v.set_mode(emu.now_s, Mode.OFFBOARD).name == "ACCEPTED"
    for _ in range(3):
        _handle(
            emu, _sp(0, pos=(1e30, -1e30, 1e30), vel=(1e30, 0, 0), acc=(1e30, 1e30, 1e30), yaw=1e30)
        )
    emu.advance(emu.now_s + 0.9)
    emu.emit_telemetry()
    assert v.mode is Mode.OFFBOARD
    assert np.isfinite(emu.phys.pos).all() and np.isfinite(emu.phys.yaw).all()
    assert np.hypot(*emu.phys.vel[0, :2]) <= 12.0 * 1.05  # limits hold


def test_fuzzed_fields_of_handled_messages_never_raise() -> None:
    import random

    rng = random.Random(11)
    specials = [math.nan, math.inf, -math.inf, 1e30, -1e30, 0.0, 1.0, -1.0, 129.0, 21196.0]

    def f() -> float:
        return rng.choice(specials) if rng.random() < 0.5 else rng.uniform(-1e4, 1e4)

    commands = [400, 22, 21, 20, 176, 17, 192, 178, 179, 511, 510, 512, 520, 31000]
    for autopilot in ("px4", "ardupilot"):
        emu = _emu(autopilot)
        link = emu.links[0]
        for k in range(600):
            kind = k % 6
            if kind == 0:
                msg = ENC.command_long_encode(
                    1, 1, rng.choice(commands), 0, *[f() for _ in range(7)]
                )
            elif kind == 1:
                msg = ENC.command_int_encode(
                    1,
                    1,
                    rng.choice([0, 1, 3, 5, 6, 7]),
                    rng.choice(commands),
                    0,
                    0,
                    *[f() for _ in range(4)],
                    rng.randint(-(2**31), 2**31 - 1),
                    rng.randint(-(2**31), 2**31 - 1),
                    f(),
                )
            elif kind == 2:
                msg = ENC.set_position_target_local_ned_encode(
                    0,
                    1,
                    1,
                    rng.choice([0, 1, 7, 8, 9, 12, 21]),
                    rng.randrange(1 << 16),
                    *[f() for _ in range(11)],
                )
            elif kind == 3:
                msg = ENC.set_position_target_global_int_encode(
                    0,
                    1,
                    1,
                    rng.choice([0, 3, 5, 6, 11]),
                    rng.randrange(1 << 16),
                    rng.randint(-(2**31), 2**31 - 1),
                    rng.randint(-(2**31), 2**31 - 1),
                    *[f() for _ in range(9)],
                )
            elif kind == 4:
                name = rng.choice([s.name for s in link.vehicle.params.specs] + ["NOPE"])
                msg = ENC.param_set_encode(1, 1, name.encode(), f(), rng.choice([1, 2, 6, 9, 42]))
            else:
                msg = ENC.set_mode_encode(1, rng.randrange(256), rng.randrange(1 << 32))
            _handle(emu, msg)
            if k % 50 == 0:
                emu.advance(emu.now_s + 0.5)
                emu.emit_telemetry()
        assert np.isfinite(emu.phys.pos).all()
