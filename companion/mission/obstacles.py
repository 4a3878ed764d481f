"""The seeded random ball-obstacle generator: same parameters and seed, same balls."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from companion.mission.schema import Ball, RandomObstacles


class GenerationError(ValueError):
    """The generator could not place all the balls it was asked for."""


def generate_balls(
    spec: RandomObstacles,
    keep_clear_m: Sequence[Sequence[float]],
    existing: Sequence[Ball] = (),
) -> tuple[Ball, ...]:
    """Place ``spec.count`` balls by rejection sampling with ``numpy.random.default_rng(seed)``.

    A candidate (centre uniform in the region box, radius uniform in the range) is refused if
    its surface comes within ``spec.min_gap_m`` of any point of ``keep_clear_m`` (starts and
    target, ENU [m]) or within ``spec.min_spacing_m`` of an already placed ball (``existing``
    balls included). Raises GenerationError after ``spec.max_tries`` candidates.
    """
    rng = np.random.default_rng(spec.seed)
    lo = np.asarray(spec.region_min_m, dtype=float)
    hi = np.asarray(spec.region_max_m, dtype=float)
    r_lo, r_hi = spec.radius_range_m
    keep = np.asarray(keep_clear_m, dtype=float).reshape(-1, 3)
    centres: list[np.ndarray] = [np.asarray(b.center_m, dtype=float) for b in existing]
    radii: list[float] = [b.radius_m for b in existing]
    placed: list[Ball] = []
    tries = 0
    while len(placed) < spec.count:
        if tries >= spec.max_tries:
            raise GenerationError(
                f"placed only {len(placed)} of {spec.count} balls in {spec.max_tries} tries "
                "(expected a larger region, fewer or smaller balls, or a smaller gap)"
            )
        tries += 1
        c = rng.uniform(lo, hi)
        r = float(rng.uniform(r_lo, r_hi))
        if keep.size and np.min(np.linalg.norm(keep - c, axis=1)) - r < spec.min_gap_m:
            continue
        if centres:
            gaps = np.linalg.norm(np.asarray(centres) - c, axis=1) - np.asarray(radii) - r
            if np.min(gaps) < spec.min_spacing_m:
                continue
        centres.append(c)
        radii.append(r)
        placed.append(Ball(center_m=(float(c[0]), float(c[1]), float(c[2])), radius_m=r))
    return tuple(placed)
