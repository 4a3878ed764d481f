"""Run reports: the sampled trajectory of a swarm, its summary metrics, data file and plots.

``write_report`` is imported lazily so that ``companion.report.trajectory`` (used by producers
such as the companion runtime) does not pull in matplotlib.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from companion.report.trajectory import Trajectory

if TYPE_CHECKING:
    from companion.report.writer import build_summary, write_report

__all__ = ["Trajectory", "build_summary", "write_report"]


def __getattr__(name: str) -> Any:
    if name in ("write_report", "build_summary"):
        from companion.report import writer

        return getattr(writer, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
