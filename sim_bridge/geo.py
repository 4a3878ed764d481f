"""Geodetic helpers (pure): boot points, per-vehicle EKF origins, local NED <-> geodetic via pymap3d."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymap3d

from .physics import F64


@dataclass(frozen=True, slots=True)
class Geodetic:
    lat_deg: float
    lon_deg: float
    alt_m: float


@dataclass(frozen=True, slots=True)
class Layout:
    """Where each vehicle booted and what its EKF origin is.

    ``origin_*``: (N,) EKF origin of each vehicle (geodetic, alt AMSL [m]).
    ``start_ned``: (N, 3) boot position in each vehicle's own local NED frame [m].
    """

    origin_lat_deg: F64
    origin_lon_deg: F64
    origin_alt_m: F64
    start_ned: F64


def layout(
    world: Geodetic, starts_enu_m: F64, rng: np.random.Generator, origin_offset_m: float = 4.0
) -> Layout:
    """Boot vehicles on the ground at ``starts_enu_m`` (x, y of the world ENU frame, z ignored).

    Each EKF origin is the boot point moved by a random horizontal offset of about
    ``origin_offset_m`` and a vertical one within +-1 m (where the GPS first locked), so no two
    vehicles, and no vehicle and the world origin, share a local frame.
    """
    n = starts_enu_m.shape[0]
    e, nn = starts_enu_m[:, 0], starts_enu_m[:, 1]
    u = np.zeros(n)
    blat, blon, balt = pymap3d.enu2geodetic(e, nn, u, world.lat_deg, world.lon_deg, world.alt_m)
    ang = rng.uniform(0.0, 2.0 * np.pi, n)
    rad = origin_offset_m * rng.uniform(0.5, 1.0, n) if origin_offset_m > 0 else np.zeros(n)
    dz = rng.uniform(-1.0, 1.0, n) if origin_offset_m > 0 else np.zeros(n)
    olat, olon, oalt = pymap3d.ned2geodetic(
        rad * np.cos(ang), rad * np.sin(ang), dz, blat, blon, balt
    )
    sn, se, sd = pymap3d.geodetic2ned(blat, blon, balt, olat, olon, oalt)
    return Layout(
        np.atleast_1d(np.asarray(olat, dtype=np.float64)),
        np.atleast_1d(np.asarray(olon, dtype=np.float64)),
        np.atleast_1d(np.asarray(oalt, dtype=np.float64)),
        np.stack([np.atleast_1d(sn), np.atleast_1d(se), np.atleast_1d(sd)], axis=1).astype(
            np.float64
        ),
    )


def ned_to_geodetic(lay: Layout, ned: F64) -> tuple[F64, F64, F64]:
    """(N, 3) local NED of every vehicle -> (lat, lon, alt AMSL), each (N,)."""
    lat, lon, alt = pymap3d.ned2geodetic(
        ned[:, 0], ned[:, 1], ned[:, 2], lay.origin_lat_deg, lay.origin_lon_deg, lay.origin_alt_m
    )
    return (
        np.asarray(lat, dtype=np.float64),
        np.asarray(lon, dtype=np.float64),
        np.asarray(alt, dtype=np.float64),
    )


def geodetic_to_ned(lay: Layout, i: int, lat: float, lon: float, alt: float) -> F64:
    """A geodetic point in vehicle ``i``'s local NED frame [m]."""
    n, e, d = pymap3d.geodetic2ned(
        lat, lon, alt, lay.origin_lat_deg[i], lay.origin_lon_deg[i], lay.origin_alt_m[i]
    )
    return np.array([float(n), float(e), float(d)])
