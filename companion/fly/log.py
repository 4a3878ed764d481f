"""Per-vehicle flight log: control samples to .npz parts as the flight goes, events to JSON lines.

On disk, in the vehicle's folder:

- ``events.jsonl``: one JSON object per line, written (line-buffered) as it happens;
- ``samples.part-NNNNN.npz``: the samples since the previous part, written atomically (a
  temporary file renamed) at least every ``PART_S`` seconds of vehicle *or* wall time, so a
  SIGKILL loses at most that much; the rows are dropped from memory once written, so memory
  stays flat however long the flight;
- ``samples.npz``: the parts merged, written at a clean exit (then the parts are removed).

``load_samples`` reads either: after a hard kill the parts are all there is.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Self

import numpy as np

from companion.fly.control import Setpoint

log = logging.getLogger(__name__)

SAMPLE_FIELDS_3 = (
    "q_m",
    "v_m_s",
    "vel_sp_m_s",
    "acc_sp_m_s2",
    "u_m_s2",
    "f_attract",
    "f_repulse",
    "f_formation",
    "f_escape",
    "goal_m",
)
SAMPLE_FIELDS_1 = ("t_s", "tracking_error_m", "clearance_m", "latency_ms", "n_present")
SAMPLES = "samples.npz"
PART_GLOB = "samples.part-*.npz"
#: a part is written at least this often, in vehicle time and in wall time [s]
PART_S = 0.5


class VehicleLog:
    """``samples.npz`` (arrays named in SAMPLE_FIELDS_*, plus ``phase`` codes and
    ``escape_active``) and ``events.jsonl`` (one JSON object per line, with ``t_s``) in ``folder``.

    t_s is the vehicle's swarm clock [s] (UNIX time from SYSTEM_TIME when available).
    """

    def __init__(
        self,
        folder: Path | None,
        vehicle_id: str,
        *,
        part_s: float = PART_S,
        wall: Callable[[], float] = time.monotonic,
    ) -> None:
        self.folder = folder
        self.vehicle_id = vehicle_id
        self._rows: dict[str, list[Any]] = _empty_rows()
        self._events: IO[str] | None = None
        self._phases: list[str] = []
        self.part_s = part_s
        self._wall = wall
        self._parts = 0
        self._part_t: float | None = None  # vehicle time of the first sample not yet written
        self._part_wall = wall()
        self.n_samples = 0

    def __enter__(self) -> Self:
        if self.folder is not None:
            self.folder.mkdir(parents=True, exist_ok=True)
            for old in (*self.folder.glob(PART_GLOB), self.folder / SAMPLES):
                old.unlink(missing_ok=True)  # a previous flight's, in a reused folder
            self._events = (self.folder / "events.jsonl").open("w", buffering=1)
        return self

    def __exit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.flush()
        if self._events is not None:
            self._events.close()

    def event(self, t_s: float | None, kind: str, **fields: Any) -> None:
        if self._events is not None:
            rec = {"t_s": t_s, "vehicle": self.vehicle_id, "event": kind, **fields}
            self._events.write(json.dumps(rec, default=_jsonable) + "\n")

    def sample(
        self,
        t_s: float,
        phase: str,
        q_m: np.ndarray,
        v_m_s: np.ndarray,
        sp: Setpoint,
        latency_ms: float,
        n_present: int,
    ) -> None:
        r = self._rows
        if phase not in self._phases:
            self._phases.append(phase)
        r["t_s"].append(t_s)
        r["phase"].append(self._phases.index(phase))
        r["q_m"].append(q_m)
        r["v_m_s"].append(v_m_s)
        r["vel_sp_m_s"].append(sp.vel_m_s)
        r["acc_sp_m_s2"].append(sp.acc_m_s2)
        r["u_m_s2"].append(sp.u_m_s2)
        r["f_attract"].append(sp.f_attract)
        r["f_repulse"].append(sp.f_repulse)
        r["f_formation"].append(sp.f_formation)
        r["f_escape"].append(sp.f_escape)
        r["goal_m"].append(sp.goal_m)
        r["tracking_error_m"].append(sp.tracking_error_m)
        r["clearance_m"].append(sp.clearance_m)
        r["latency_ms"].append(latency_ms)
        r["n_present"].append(n_present)
        r["escape_active"].append(sp.escape_active)
        self.n_samples += 1
        if self._part_t is None:
            self._part_t = t_s
        if t_s - self._part_t >= self.part_s or self._wall() - self._part_wall >= self.part_s:
            self.write_part()

    def write_part(self) -> None:
        """The samples not yet on disk as the next part (atomically); then forget them."""
        self._part_t, self._part_wall = None, self._wall()
        if self.folder is None or not self._rows["t_s"]:
            if self.folder is None:
                self._rows = _empty_rows()
            return
        self._parts += 1
        _save(
            self.folder / f"samples.part-{self._parts:05d}.npz",
            _pack(self._arrays(self._rows)),
            compress=False,
        )
        self._rows = _empty_rows()

    def _arrays(self, r: dict[str, list[Any]]) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        for k in SAMPLE_FIELDS_3:
            out[k] = np.asarray(r[k], dtype=float).reshape(-1, 3)
        for k in SAMPLE_FIELDS_1:
            out[k] = np.asarray(r[k], dtype=float).reshape(-1)
        out["phase"] = np.asarray(r["phase"], dtype=np.int16)
        out["escape_active"] = np.asarray(r["escape_active"], dtype=bool)
        out["phase_names"] = np.asarray(self._phases, dtype=str)
        out["vehicle_id"] = np.asarray(self.vehicle_id)
        return out

    def flush(self) -> None:
        """Write what is left and merge the parts into ``samples.npz`` (a clean exit)."""
        if self.folder is None:
            return
        self.write_part()
        merged = load_samples(self.folder)
        if merged is None:
            merged = self._arrays(_empty_rows())
        _save(self.folder / SAMPLES, merged)
        for part in self.folder.glob(PART_GLOB):
            part.unlink()


def _empty_rows() -> dict[str, list[Any]]:
    return {k: [] for k in (*SAMPLE_FIELDS_3, *SAMPLE_FIELDS_1, "phase", "escape_active")}


#: a part's columns: each per-sample field's, in this order (3 for a vector, else 1)
_PACKED = (*SAMPLE_FIELDS_3, *SAMPLE_FIELDS_1, "phase", "escape_active")
_WIDTH = {k: 3 if k in SAMPLE_FIELDS_3 else 1 for k in _PACKED}
_DTYPE = {"phase": np.int16, "escape_active": bool}


def _pack(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A part's arrays as one float table (``packed``) plus the names: three entries in an
    uncompressed npz cost a part a fifth of the CPU of nineteen compressed ones (float64 holds
    the phase codes and flags exactly; ``_unpack`` gives the arrays back as they were)."""
    cols = [arrays[k].astype(float).reshape(-1, _WIDTH[k]) for k in _PACKED]
    return {
        "packed": np.concatenate(cols, axis=1),
        "phase_names": arrays["phase_names"],
        "vehicle_id": arrays["vehicle_id"],
    }


def _unpack(part: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    if "packed" not in part:
        return part
    table = part["packed"]
    out: dict[str, np.ndarray] = {}
    col = 0
    for k in _PACKED:
        w = _WIDTH[k]
        block = table[:, col : col + w] if w == 3 else table[:, col]
        out[k] = np.ascontiguousarray(block, dtype=_DTYPE.get(k, float))
        col += w
    out["phase_names"] = part["phase_names"]
    out["vehicle_id"] = part["vehicle_id"]
    return out


def _save(path: Path, arrays: dict[str, np.ndarray], *, compress: bool = True) -> None:
    """Write atomically: a reader (or a kill) sees the whole file or none of it."""
    tmp = path.with_name(f".{path.name}.tmp")  # not matched by PART_GLOB
    with tmp.open("wb") as f:
        (np.savez_compressed if compress else np.savez)(f, allow_pickle=False, **arrays)
    tmp.replace(path)


def has_samples(folder: Path) -> bool:
    return (folder / SAMPLES).is_file() or any(folder.glob(PART_GLOB))


def load_samples(folder: Path) -> dict[str, np.ndarray] | None:
    """A vehicle's samples: ``samples.npz``, else its parts merged (a companion that was
    killed); None when there are none."""
    path = folder / SAMPLES
    if path.exists():
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    parts = sorted(folder.glob(PART_GLOB))
    if not parts:
        return None
    loaded = []
    for part in parts:
        with np.load(part) as z:
            loaded.append(_unpack({k: z[k] for k in z.files}))
    last = loaded[-1]  # phase names only grow: the last part's names every code
    out: dict[str, np.ndarray] = {}
    for k, v in last.items():
        if k in ("phase_names", "vehicle_id"):
            out[k] = v
        else:
            out[k] = np.concatenate([p[k] for p in loaded])
    return out


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return str(x)
