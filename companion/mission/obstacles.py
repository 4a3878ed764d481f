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
    # placed balls (the existing ones first) in preallocated arrays: a try costs one norm
    n = len(existing)
    centres = np.empty((n + spec.count, 3))
    radii = np.empty(n + spec.count)
    for k, b in enumerate(existing):
        centres[k] = b.center_m
        radii[k] = b.radius_m
    placed: list[Ball] = []
    tries = 0
    while len(placed) < spec.count:
        if tries >= spec.max_tries:
            raise GenerationError(
                f"placed only {len(placed)} of {spec.count} balls in {spec.max_tries} tries "
                "(expected a larger region, fewer or smaller balls, or a smaller gap)"
            )
        # a batch of candidates, the same draws as one rng.uniform(lo, hi) then one
        # rng.uniform(r_lo, r_hi) per candidate; those that clear the starts, the target and
        # the balls placed before the batch are then checked in order against the batch's own
        batch = min(_BATCH, spec.max_tries - tries)
        u = rng.random((batch, 4))
        cs = lo + (hi - lo) * u[:, :3]
        rs = r_lo + (r_hi - r_lo) * u[:, 3]
        ok = np.ones(batch, dtype=bool)
        if keep.size:
            ok &= _distances(cs, keep).min(axis=1) - rs >= spec.min_gap_m
        n0 = n
        if n0:
            gaps = _distances(cs, centres[:n0]) - radii[:n0]
            ok &= gaps.min(axis=1) - rs >= spec.min_spacing_m
        for k in range(batch):
            tries += 1
            if not ok[k]:
                continue
            c, r = cs[k], float(rs[k])
            if n > n0:
                gaps_new = np.linalg.norm(centres[n0:n] - c, axis=1) - radii[n0:n] - r
                if np.min(gaps_new) < spec.min_spacing_m:
                    continue
            centres[n] = c
            radii[n] = r
            n += 1
            placed.append(Ball(center_m=(float(c[0]), float(c[1]), float(c[2])), radius_m=r))
            if len(placed) == spec.count:
                break
    return tuple(placed)


_BATCH = 256  # candidates drawn and tested together


def _distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) Euclidean distances between rows, bit for bit np.linalg.norm(a - b)."""
    d2 = np.square(a[:, None, 0] - b[None, :, 0])
    d2 += np.square(a[:, None, 1] - b[None, :, 1])
    d2 += np.square(a[:, None, 2] - b[None, :, 2])
    out: np.ndarray = np.sqrt(d2, out=d2)
    return out
