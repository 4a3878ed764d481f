"""Lattice formations for the mission file: slot offsets of N followers and their starts."""

from __future__ import annotations

import math
from collections.abc import Sequence

Vec3 = tuple[float, float, float]


def _middle_out(row: list[Vec3], take: int) -> list[Vec3]:
    """``take`` points of one row, from its middle outwards (symmetric when it can be)."""
    order = sorted(range(len(row)), key=lambda i: (abs(row[i][1]), -row[i][1]))
    return [row[i] for i in sorted(order[:take], key=lambda i: -row[i][1])]


def lattice_offsets(shape: str, followers: int, side_m: float) -> list[Vec3]:
    """Offsets (formation frame: x forward, y left, z up) [m] of ``followers`` slots.

    triangular: row k (k = 1, 2, ...) holds k + 1 slots at x = -k side sqrt(3)/2, spaced
    ``side_m`` across, so every slot has neighbours at exactly ``side_m``;
    square: rows of w = ceil(sqrt(followers + 1)) slots, ``side_m`` apart, the leader's slot in
    the middle of the front row. A partial last row is filled from the middle out.
    """
    rows: list[list[Vec3]] = []
    if shape == "triangular":
        k = 1
        while sum(len(r) for r in rows) < followers:
            x = -k * side_m * math.sqrt(3.0) / 2.0
            rows.append([(x, (k / 2.0 - m) * side_m, 0.0) for m in range(k + 1)])
            k += 1
    elif shape == "square":
        w = math.ceil(math.sqrt(followers + 1))
        ys = [(w - 1) / 2.0 * side_m - m * side_m for m in range(w)]
        lead_col = min(range(w), key=lambda m: (abs(ys[m]), -ys[m]))
        rows.append([(0.0, y, 0.0) for m, y in enumerate(ys) if m != lead_col])
        k = 1
        while sum(len(r) for r in rows) < followers:
            rows.append([(-k * side_m, y, 0.0) for y in ys])
            k += 1
    else:
        raise ValueError(f"unknown lattice shape {shape!r} (expected triangular or square)")
    out: list[Vec3] = []
    for row in rows:
        left = followers - len(out)
        out += row if len(row) <= left else _middle_out(row, left)
    return [(round(x, 6) + 0.0, round(y, 6) + 0.0, z) for x, y, z in out]


def lattice_starts(
    leader_start_m: Sequence[float],
    target_m: Sequence[float],
    heading_deg: float | None,
    offsets: Sequence[Vec3],
) -> list[Vec3]:
    """ENU starts [m]: each slot around the leader's start, the formation turned to its
    heading (``heading_deg`` CCW from east, or None for start -> target, as the core does)."""
    if heading_deg is None:
        psi = math.atan2(target_m[1] - leader_start_m[1], target_m[0] - leader_start_m[0])
    else:
        psi = math.radians(heading_deg)
    c, s = math.cos(psi), math.sin(psi)
    x0, y0, z0 = (float(a) for a in leader_start_m)
    return [
        (round(x0 + c * x - s * y, 6), round(y0 + s * x + c * y, 6), round(z0 + z, 6))
        for x, y, z in offsets
    ]
