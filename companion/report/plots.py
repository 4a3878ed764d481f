"""PNG plots of a run in the style of the paper's Fig. 3-5 (matplotlib, Agg backend, no display).

- trajectories_3d.png: 3-D paths of all vehicles among the shaded obstacle balls (equal
                       horizontal scale, height stretched when it is flat so climbs show)
- tracking_errors.png: each follower's formation tracking error ||q_i - s_i|| over time
- top_view.png:        the same paths seen from above, obstacles as discs
- side_view.png:       altitude against distance along the leader's start -> target line

Legends sit outside the axes, so they never cover a path. Followers alternate solid and
dashed lines, so two mirrored followers whose paths coincide in a view stay apart.
- escape.png:          when each vehicle's rotating field was on (only if it ever was)
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import LightSource  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from companion.report.metrics import Scene  # noqa: E402
from companion.report.trajectory import Trajectory  # noqa: E402

LEADER_COLOUR = "#c0392b"
OBSTACLE_COLOUR = "#8fa3b8"
DPI = 120
# Above this many balls the 3-D plot draws markers instead of shaded spheres (speed).
MAX_SHADED_BALLS = 150
# The 3-D box is at least this tall relative to its longest side: a 15 m climb over 200 m
# would otherwise be a flat line.
MIN_HEIGHT_ASPECT = 0.3
FOLLOWER_STYLES = ("-", "--")
LEGEND_ROWS = 24  # entries per legend column


def _follower_colours(n: int) -> list[Any]:
    cmap = plt.get_cmap("tab10")
    skip_red = [cmap(k) for k in range(10) if k != 3]  # red is the leader's
    return [skip_red[k % len(skip_red)] for k in range(n)]


def _colours(tr: Trajectory) -> list[Any]:
    followers = iter(_follower_colours(tr.n_vehicles))
    return [LEADER_COLOUR if i == tr.leader else next(followers) for i in range(tr.n_vehicles)]


def _styles(tr: Trajectory) -> list[str]:
    """Line style per vehicle: the leader solid, followers alternating solid / dashed."""
    out, k = [], 0
    for i in range(tr.n_vehicles):
        if i == tr.leader:
            out.append("-")
        else:
            out.append(FOLLOWER_STYLES[k % len(FOLLOWER_STYLES)])
            k += 1
    return out


def _legend(ax: Any, entries: int) -> None:
    """The legend to the right of the axes, one column per LEGEND_ROWS entries."""
    ax.legend(
        loc="upper left",
        bbox_to_anchor=(1.02, 1.0),
        borderaxespad=0.0,
        fontsize=8,
        ncol=max(1, -(-entries // LEGEND_ROWS)),
        framealpha=0.85,
    )


def _bounds(tr: Trajectory, scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box around the paths, the target and the balls near them [m]."""
    pts = tr.q_m.reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]  # merged logs may have gaps (NaN)
    if pts.shape[0] == 0:
        pts = scene.target_m[None, :]
    lo = np.minimum(pts.min(axis=0), scene.target_m)
    hi = np.maximum(pts.max(axis=0), scene.target_m)
    c, r = scene.obstacle_centres_m, scene.obstacle_radii_m
    if r.size:
        margin = 0.15 * float(np.max(hi - lo)) + float(r.max())
        near = np.all((c >= lo - margin) & (c <= hi + margin), axis=1)
        if near.any():
            lo = np.minimum(lo, (c[near] - r[near, None]).min(axis=0))
            hi = np.maximum(hi, (c[near] + r[near, None]).max(axis=0))
    ground = lo[2] >= 0.0
    lo[2] = min(lo[2], 0.0)  # show the ground
    pad = 0.04 * float(np.max(hi - lo)) + 1.0
    lo, hi = lo - pad, hi + pad
    if ground:
        lo[2] = 0.0
    return lo, hi


def _title(ax: Any, text: str) -> None:
    if text:
        ax.set_title(text, fontsize=10)


Contact = tuple[float, float, float]  # where a collision event began, ENU [m]


def plot_trajectories_3d(
    path: Path,
    tr: Trajectory,
    scene: Scene,
    *,
    title: str = "",
    contacts: Sequence[Contact] = (),
) -> None:
    fig = plt.figure(figsize=(9.0, 6.0), dpi=DPI)
    ax: Any = fig.add_subplot(projection="3d")
    lo, hi = _bounds(tr, scene)
    _draw_balls(ax, scene, lo, hi)
    colours, styles = _colours(tr), _styles(tr)
    for i, vid in enumerate(tr.vehicle_ids):
        q = tr.q_m[:, i]
        lead = i == tr.leader
        ax.plot(
            q[:, 0],
            q[:, 1],
            q[:, 2],
            color=colours[i],
            ls=styles[i],
            lw=2.4 if lead else 1.2,
            zorder=10 if lead else 5,
            label=f"{vid} (leader)" if lead else vid,
        )
        seen = np.flatnonzero(np.all(np.isfinite(q), axis=1))
        if seen.size:
            first, last = q[seen[0]], q[seen[-1]]
            ax.scatter(*first, color=colours[i], marker="o", s=22, depthshade=False, zorder=11)
            ax.scatter(*last, color=colours[i], marker="s", s=14, depthshade=False, zorder=11)
    ax.scatter(
        *scene.target_m,
        color="gold",
        edgecolor="black",
        marker="*",
        s=220,
        depthshade=False,
        zorder=12,
        label="target",
    )
    if contacts:
        c = np.asarray(contacts, dtype=float)
        ax.scatter(
            c[:, 0],
            c[:, 1],
            c[:, 2],
            color="red",
            marker="x",
            s=60,
            depthshade=False,
            zorder=13,
            label="collision",
        )
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    span = np.maximum(hi - lo, 1e-6)
    aspect = span / span.max()
    stretch = max(1.0, MIN_HEIGHT_ASPECT / aspect[2])
    aspect[2] *= stretch
    ax.set_box_aspect(tuple(aspect), zoom=1.15)
    ax.set_xlabel("x east [m]", labelpad=10)
    ax.set_ylabel("y north [m]", labelpad=8)
    zlabel = "z up [m]" if stretch == 1.0 else f"z up [m] (x{stretch:.1f})"
    ax.set_zlabel(zlabel, labelpad=6)
    for axis, extent in zip((ax.xaxis, ax.yaxis, ax.zaxis), aspect, strict=True):
        axis.set_major_locator(MaxNLocator(nbins=max(2, round(7 * float(extent))), integer=True))
    ax.view_init(elev=28, azim=-60)
    _legend(ax, tr.n_vehicles + 1 + bool(contacts))
    _title(ax, title)
    fig.savefig(path, bbox_inches="tight", pad_inches=0.15)
    plt.close(fig)


def _draw_balls(ax: Any, scene: Scene, lo: np.ndarray, hi: np.ndarray) -> None:
    c, r = scene.obstacle_centres_m, scene.obstacle_radii_m
    if r.size == 0:
        return
    visible = np.all((c + r[:, None] >= lo) & (c - r[:, None] <= hi), axis=1)
    c, r = c[visible], r[visible]
    if r.size > MAX_SHADED_BALLS:
        ax.scatter(c[:, 0], c[:, 1], c[:, 2], s=4.0 * r**2, color=OBSTACLE_COLOUR, alpha=0.5)
        return
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 28), np.linspace(0, np.pi, 15))
    unit = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)])
    light = LightSource(azdeg=315, altdeg=45)
    for centre, radius in zip(c, r, strict=True):
        x, y, z = (centre[:, None, None] + radius * unit).astype(float)
        ax.plot_surface(
            x,
            y,
            z,
            color=OBSTACLE_COLOUR,
            alpha=0.45,
            linewidth=0,
            antialiased=True,
            shade=True,
            lightsource=light,
            zorder=1,
        )


def plot_top_view(
    path: Path,
    tr: Trajectory,
    scene: Scene,
    *,
    title: str = "",
    contacts: Sequence[Contact] = (),
) -> None:
    lo, hi = _bounds(tr, scene)
    span = hi - lo
    width = 8.0
    height = float(np.clip(width * span[1] / max(span[0], 1e-6), 3.0, 8.0)) + 0.8
    fig, ax = plt.subplots(figsize=(width, height), dpi=DPI)
    for centre, radius in zip(scene.obstacle_centres_m, scene.obstacle_radii_m, strict=True):
        ax.add_patch(Circle((centre[0], centre[1]), radius, color=OBSTACLE_COLOUR, alpha=0.5))
        if scene.vehicle_radius_m > 0:
            ax.add_patch(
                Circle(
                    (centre[0], centre[1]),
                    radius + scene.vehicle_radius_m,
                    fill=False,
                    ls=":",
                    lw=0.6,
                    color=OBSTACLE_COLOUR,
                )
            )
    colours, styles = _colours(tr), _styles(tr)
    for i, vid in enumerate(tr.vehicle_ids):
        q = tr.q_m[:, i]
        lead = i == tr.leader
        label = f"{vid} (leader)" if lead else vid
        ax.plot(
            q[:, 0], q[:, 1], color=colours[i], ls=styles[i], lw=2.2 if lead else 1.0, label=label
        )
        seen = np.flatnonzero(np.all(np.isfinite(q), axis=1))
        if seen.size:
            ax.plot(*q[seen[0], :2], "o", color=colours[i], ms=4)
            ax.plot(*q[seen[-1], :2], "s", color=colours[i], ms=3)
    ax.plot(*scene.target_m[:2], "*", color="gold", mec="black", ms=15, label="target")
    if contacts:
        c = np.asarray(contacts, dtype=float)
        ax.plot(c[:, 0], c[:, 1], "x", color="red", ms=9, mew=2, label="collision")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.grid(True, lw=0.3)
    _legend(ax, tr.n_vehicles + 1 + bool(contacts))
    _title(ax, title)
    fig.savefig(path, bbox_inches="tight", pad_inches=0.1)
    plt.close(fig)


def _track_axis(tr: Trajectory, scene: Scene) -> np.ndarray:
    """Unit horizontal vector from the leader's first seen position to the target."""
    q = tr.q_m[:, tr.leader]
    seen = np.flatnonzero(np.all(np.isfinite(q), axis=1))
    start = q[seen[0]] if seen.size else np.zeros(3)
    d = scene.target_m - start
    d[2] = 0.0
    n = float(np.linalg.norm(d))
    return d / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])


def plot_side_view(
    path: Path,
    tr: Trajectory,
    scene: Scene,
    *,
    title: str = "",
    contacts: Sequence[Contact] = (),
) -> None:
    """Altitude over the distance along the leader's start -> target line (horizontal)."""
    axis = _track_axis(tr, scene)
    q0 = tr.q_m[:, tr.leader]
    seen = np.flatnonzero(np.all(np.isfinite(q0), axis=1))
    origin = q0[seen[0]] if seen.size else np.zeros(3)

    def along(p: np.ndarray) -> np.ndarray:
        return np.asarray((p - origin) @ axis)

    fig, ax = plt.subplots(figsize=(9.0, 3.8), dpi=DPI)
    for centre, radius in zip(scene.obstacle_centres_m, scene.obstacle_radii_m, strict=True):
        ax.add_patch(Circle((float(along(centre)), centre[2]), radius, color=OBSTACLE_COLOUR,
                            alpha=0.35))  # fmt: skip
    colours, styles = _colours(tr), _styles(tr)
    for i, vid in enumerate(tr.vehicle_ids):
        q = tr.q_m[:, i]
        lead = i == tr.leader
        ax.plot(along(q), q[:, 2], color=colours[i], ls=styles[i], lw=2.2 if lead else 1.0,
                label=f"{vid} (leader)" if lead else vid)  # fmt: skip
    ax.plot(along(scene.target_m), scene.target_m[2], "*", color="gold", mec="black", ms=15,
            label="target")  # fmt: skip
    if contacts:
        c = np.asarray(contacts, dtype=float)
        ax.plot(along(c), c[:, 2], "x", color="red", ms=9, mew=2, label="collision")
    z = tr.q_m[..., 2][np.isfinite(tr.q_m[..., 2])]
    top = max(float(z.max()) if z.size else 0.0, float(scene.target_m[2])) * 1.15 + 1.0
    ax.set_ylim(min(0.0, float(z.min()) if z.size else 0.0), top)
    ax.axhline(0.0, color="#8b6f47", lw=1.0)
    ax.set_xlabel("distance along start -> target [m]")
    ax.set_ylabel("z up [m]")
    ax.grid(True, lw=0.3)
    _legend(ax, tr.n_vehicles + 1 + bool(contacts))
    _title(ax, title)
    fig.savefig(path, bbox_inches="tight", pad_inches=0.1)
    plt.close(fig)


def plot_tracking_errors(path: Path, tr: Trajectory, *, title: str = "") -> None:
    fig, ax = plt.subplots(figsize=(8.0, 4.2), dpi=DPI)
    followers = [i for i in range(tr.n_vehicles) if i != tr.leader]
    colours, styles = _colours(tr), _styles(tr)
    for i in followers:
        ax.plot(tr.t_s, tr.tracking_error_m[:, i], color=colours[i], ls=styles[i], lw=1.2,
                label=tr.vehicle_ids[i])  # fmt: skip
    if tr.escape_active[:, tr.leader].any():
        _shade_active(ax, tr.t_s, tr.escape_active[:, tr.leader], "leader's rotating field on")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("tracking error $\\|q_i - s_i\\|$ [m]")
    ax.set_xlim(float(tr.t_s[0]), float(tr.t_s[-1]) if tr.n_samples > 1 else 1.0)
    ax.set_ylim(bottom=0.0)
    ax.grid(True, lw=0.3)
    if followers:
        _legend(ax, len(followers) + 1)
    else:
        ax.text(0.5, 0.5, "no followers", ha="center", transform=ax.transAxes)
    _title(ax, title)
    fig.savefig(path, bbox_inches="tight", pad_inches=0.1)
    plt.close(fig)


def _shade_active(ax: Any, t: np.ndarray, active: np.ndarray, label: str) -> None:
    on = np.flatnonzero(np.diff(np.concatenate([[0], active.astype(int), [0]])) == 1)
    off = np.flatnonzero(np.diff(np.concatenate([[0], active.astype(int), [0]])) == -1)
    for k, (a, b) in enumerate(zip(on.tolist(), off.tolist(), strict=True)):
        ax.axvspan(
            float(t[a]),
            float(t[min(b, t.size - 1)]),
            color="#f5cba7",
            alpha=0.5,
            lw=0,
            label=label if k == 0 else None,
        )


def plot_escape(path: Path, tr: Trajectory, *, title: str = "") -> None:
    n = tr.n_vehicles
    fig, ax = plt.subplots(figsize=(8.0, 1.0 + 0.35 * n), dpi=DPI)
    colours = _colours(tr)
    for i in range(n):
        active = tr.escape_active[:, i].astype(float)
        ax.fill_between(
            tr.t_s, i - 0.4 * active, i + 0.4 * active, step="post", color=colours[i], lw=0
        )
        ax.axhline(i, color="#dddddd", lw=0.5, zorder=0)
    ax.set_yticks(range(n), list(tr.vehicle_ids))
    ax.set_ylim(-0.6, n - 0.4)
    ax.invert_yaxis()
    ax.set_xlabel("time [s]")
    ax.set_xlim(float(tr.t_s[0]), float(tr.t_s[-1]) if tr.n_samples > 1 else 1.0)
    _title(ax, title or "rotating field active")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_plots(
    out_dir: Path,
    tr: Trajectory,
    scene: Scene,
    *,
    title: str = "",
    contacts: Sequence[Contact] = (),
) -> list[str]:
    """Write every plot into ``out_dir``; returns the file names written.

    ``contacts``: positions where collision events began, marked with a red x.
    """
    names = ["trajectories_3d.png", "top_view.png", "side_view.png", "tracking_errors.png"]
    plot_trajectories_3d(out_dir / names[0], tr, scene, title=title, contacts=contacts)
    plot_top_view(out_dir / names[1], tr, scene, title=title, contacts=contacts)
    plot_side_view(out_dir / names[2], tr, scene, title=title, contacts=contacts)
    plot_tracking_errors(out_dir / names[3], tr, title=title)
    if tr.escape_active.any():
        names.append("escape.png")
        plot_escape(out_dir / names[4], tr, title=title)
    return names
