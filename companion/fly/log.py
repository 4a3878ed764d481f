"""Per-vehicle flight log: control samples to an .npz, events to JSON lines; flushed on exit."""

from __future__ import annotations

import json
import logging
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


class VehicleLog:
    """``samples.npz`` (arrays named in SAMPLE_FIELDS_*, plus ``phase`` codes and
    ``escape_active``) and ``events.jsonl`` (one JSON object per line, with ``t_s``) in ``folder``.

    t_s is the vehicle's swarm clock [s] (UNIX time from SYSTEM_TIME when available).
    """

    def __init__(self, folder: Path | None, vehicle_id: str) -> None:
        self.folder = folder
        self.vehicle_id = vehicle_id
        self._rows: dict[str, list[Any]] = {
            k: [] for k in (*SAMPLE_FIELDS_3, *SAMPLE_FIELDS_1, "phase", "escape_active")
        }
        self._events: IO[str] | None = None
        self._phases: list[str] = []

    def __enter__(self) -> Self:
        if self.folder is not None:
            self.folder.mkdir(parents=True, exist_ok=True)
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

    @property
    def n_samples(self) -> int:
        return len(self._rows["t_s"])

    def arrays(self) -> dict[str, np.ndarray]:
        r = self._rows
        out: dict[str, np.ndarray] = {}
        for k in SAMPLE_FIELDS_3:
            out[k] = np.asarray(r[k], dtype=float).reshape(-1, 3)
        for k in SAMPLE_FIELDS_1:
            out[k] = np.asarray(r[k], dtype=float).reshape(-1)
        out["phase"] = np.asarray(r["phase"], dtype=np.int16)
        out["escape_active"] = np.asarray(r["escape_active"], dtype=bool)
        out["phase_names"] = np.asarray(self._phases, dtype=str)
        return out

    def flush(self) -> None:
        if self.folder is None:
            return
        path = self.folder / "samples.npz"
        tmp = self.folder / "samples.tmp.npz"
        arrays = self.arrays()
        arrays["vehicle_id"] = np.asarray(self.vehicle_id)
        np.savez_compressed(tmp, allow_pickle=False, **arrays)
        tmp.replace(path)


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return str(x)
