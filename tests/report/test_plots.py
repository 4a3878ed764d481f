"""The plots are written as valid PNG files of a sane size."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from companion.report.metrics import Scene
from companion.report.plots import write_plots
from tests.report.synthetic import detour_swarm, make_trajectory

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) from a PNG's IHDR chunk; fails if the file is not a PNG."""
    head = path.read_bytes()[:24]
    assert head[:8] == PNG_SIGNATURE, f"{path.name} is not a PNG"
    assert head[12:16] == b"IHDR"
    width, height = struct.unpack(">II", head[16:24])
    return int(width), int(height)


def test_plots_are_valid_pngs(tmp_path: Path) -> None:
    scene = Scene(
        target_m=np.array([200.0, 0.0, 20.0]),
        obstacle_centres_m=np.array([[100.0, -5.0, 20.0], [60.0, 40.0, 15.0]]),
        obstacle_radii_m=np.array([15.0, 8.0]),
        vehicle_radius_m=0.5,
        min_separation_m=2.0,
    )
    names = write_plots(tmp_path, detour_swarm(120), scene, title="unit")
    assert names == [
        "trajectories_3d.png", "top_view.png", "side_view.png", "tracking_errors.png", "escape.png"
    ]  # fmt: skip
    for name in names:
        w, h = png_size(tmp_path / name)
        assert 300 <= w <= 3000 and 100 <= h <= 3000, (name, w, h)
        assert (tmp_path / name).stat().st_size > 5_000, name


def test_no_escape_plot_without_escape_activity(tmp_path: Path) -> None:
    q = np.zeros((5, 1, 3))
    q[:, 0, 0] = np.arange(5.0)
    names = write_plots(tmp_path, make_trajectory(q), Scene(target_m=np.array([4.0, 0.0, 0.0])))
    assert "escape.png" not in names
    assert all((tmp_path / n).exists() for n in names)


def test_plots_survive_gaps_in_a_merged_log(tmp_path: Path) -> None:
    tr = detour_swarm(60)
    tr.q_m[10:20, 3] = np.nan  # F3 silent for a second
    tr.q_m[:, 5] = np.nan  # F5 never heard from
    tr.tracking_error_m[10:20, 3] = np.nan
    names = write_plots(tmp_path, tr, Scene(target_m=np.array([200.0, 0.0, 20.0])))
    for name in names:
        png_size(tmp_path / name)
