"""The autopilot's own speed and acceleration limits (parameters), per flavour, in SI units."""

from __future__ import annotations

import logging
from dataclasses import dataclass

from companion.errors import CommandRejected, WaitTimeout
from companion.mavlink.api import VehicleLink
from companion.mavlink.param_journal import ParamJournal

log = logging.getLogger(__name__)

# limit -> (parameter, scale to SI) per flavour
PARAMS: dict[str, dict[str, tuple[str, float]]] = {
    "px4": {
        "v_xy_m_s": ("MPC_XY_VEL_MAX", 1.0),
        "climb_m_s": ("MPC_Z_VEL_MAX_UP", 1.0),
        "descent_m_s": ("MPC_Z_VEL_MAX_DN", 1.0),
        "a_xy_m_s2": ("MPC_ACC_HOR", 1.0),
        # OFFBOARD does not shape setpoints; this is what PX4 flies its own trajectories with
        "a_z_m_s2": ("MPC_ACC_DOWN_MAX", 1.0),
        # the velocity loop's D term acts on the measured acceleration, so a feed-forward a
        # gives only a / (1 + D) (PositionControl); the setpoint is scaled to make up for it
        "vel_d_acc_xy": ("MPC_XY_VEL_D_ACC", 1.0),
        "vel_p_acc_xy": ("MPC_XY_VEL_P_ACC", 1.0),
    },
    "ardupilot": {
        "v_xy_m_s": ("WPNAV_SPEED", 0.01),
        "climb_m_s": ("WPNAV_SPEED_UP", 0.01),
        "descent_m_s": ("WPNAV_SPEED_DN", 0.01),
        "a_xy_m_s2": ("WPNAV_ACCEL", 0.01),
        # GUIDED shapes velocity + acceleration setpoints with it (AC_PosControl)
        "a_z_m_s2": ("WPNAV_ACCEL_Z", 0.01),
    },
}


@dataclass(frozen=True, slots=True)
class AutopilotLimits:
    """What the autopilot lets a setpoint do (None: not readable)."""

    v_xy_m_s: float | None = None
    climb_m_s: float | None = None
    descent_m_s: float | None = None
    a_xy_m_s2: float | None = None
    a_z_m_s2: float | None = None
    vel_d_acc_xy: float | None = None  # PX4's velocity-loop D gain on measured acceleration
    vel_p_acc_xy: float | None = None  # ... and its P gain


async def read_limits(link: VehicleLink) -> AutopilotLimits:
    values: dict[str, float | None] = {}
    for key, (name, scale) in PARAMS[link.flavour.name].items():
        try:
            values[key] = await link.get_param(name) * scale
        except (CommandRejected, WaitTimeout) as exc:
            log.warning("%s: cannot read %s: %s", link.peer, name, exc)
            values[key] = None
    return AutopilotLimits(**values)


async def raise_limits(
    link: VehicleLink, wanted: AutopilotLimits, journal: ParamJournal | None = None
) -> AutopilotLimits:
    """Raise every autopilot limit that is below ``wanted`` (never lowers one); re-read.
    Through ``journal`` (when given) each change is recorded, to be restored at the end."""
    have = await read_limits(link)
    for key, (name, scale) in PARAMS[link.flavour.name].items():
        want, got = getattr(wanted, key), getattr(have, key)  # None: not asked for
        if want is not None and got is not None and got < want - 1e-6:
            log.info("%s: raising %s from %g to %g", link.peer, name, got / scale, want / scale)
            try:
                if journal is not None:
                    await journal.set(link, name, want / scale)
                else:
                    await link.set_param(name, want / scale)
            except CommandRejected as exc:  # e.g. clamped to the parameter's maximum
                log.warning("%s: %s", link.peer, exc)
    return await read_limits(link)
