"""Vehicle local NED (at its own EKF origin) <-> the mission ENU frame, exactly, via ECEF."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymap3d
from numpy.typing import NDArray

from companion.mavlink.types import GeoPoint, Vec3

FloatArray = NDArray[np.float64]


def enu_to_ned(v: FloatArray) -> FloatArray:
    """(e, n, u) -> (n, e, -u); the same swap maps NED back to ENU."""
    return np.array([v[1], v[0], -v[2]], dtype=np.float64)


ned_to_enu = enu_to_ned


@dataclass(frozen=True, slots=True)
class VehicleFrame:
    """The affine map from one vehicle's local NED to the mission ENU: p_enu = R @ p_ned + b.

    Both frames are Cartesian tangent frames of the same ECEF, so the map is exact (a rotation
    plus an offset), built once with pymap3d from the two geodetic origins. Velocities and
    accelerations use R only. R is within ~1e-4 of the plain NED->ENU swap for origins a km apart.
    """

    rotation: FloatArray  # (3, 3)
    offset_m: FloatArray  # (3,) the vehicle origin in mission ENU [m]

    @classmethod
    def between(cls, vehicle_origin: GeoPoint, mission_origin: GeoPoint) -> VehicleFrame:
        lat0, lon0, h0 = vehicle_origin.lat_deg, vehicle_origin.lon_deg, vehicle_origin.alt_m
        lat1, lon1, h1 = mission_origin.lat_deg, mission_origin.lon_deg, mission_origin.alt_m

        def to_mission(n: float, e: float, d: float) -> FloatArray:
            x, y, z = pymap3d.ned2ecef(n, e, d, lat0, lon0, h0)
            return np.array(pymap3d.ecef2enu(x, y, z, lat1, lon1, h1), dtype=np.float64)

        b = to_mission(0.0, 0.0, 0.0)
        scale = 1000.0  # a long baseline keeps the columns well conditioned
        cols = [(to_mission(*(scale * np.eye(3)[k])) - b) / scale for k in range(3)]
        return cls(rotation=np.column_stack(cols), offset_m=b)

    def position_to_mission(self, p_ned: Vec3 | FloatArray) -> FloatArray:
        return self.rotation @ np.asarray(p_ned, dtype=np.float64) + self.offset_m

    def vector_to_mission(self, v_ned: Vec3 | FloatArray) -> FloatArray:
        return self.rotation @ np.asarray(v_ned, dtype=np.float64)

    def vector_to_ned(self, v_enu: FloatArray) -> FloatArray:
        return self.rotation.T @ v_enu

    def position_to_ned(self, p_enu: FloatArray) -> FloatArray:
        return self.rotation.T @ (p_enu - self.offset_m)


def geodetic_to_mission(point: GeoPoint, mission_origin: GeoPoint) -> FloatArray:
    """A geodetic point in the mission ENU frame [m]."""
    e, n, u = pymap3d.geodetic2enu(
        point.lat_deg,
        point.lon_deg,
        point.alt_m,
        mission_origin.lat_deg,
        mission_origin.lon_deg,
        mission_origin.alt_m,
    )
    return np.array([e, n, u], dtype=np.float64)
