"""The benchmark's per-pair Python loop computes the same law as the vectorised step, so the
speed ratio printed by benchmarks/bench_core.py compares like with like."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from companion.core import EscapeState, advance, control_params, control_step
from tests.core.helpers import make_mission

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_core.py"


@pytest.fixture(scope="module")
def bench() -> ModuleType:
    spec = importlib.util.spec_from_file_location("bench_core", BENCH)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _compare(bench: ModuleType, p, q, v, steps: int, dt: float) -> int:  # type: ignore[no-untyped-def]
    esc_v = esc_l = EscapeState.initial(p.n)
    activations = 0
    for k in range(steps):
        t = k * dt
        out = control_step(p, q, v, t, esc_v)
        u_l, esc_l = bench.loop_step(p, q, v, t, esc_l)
        np.testing.assert_allclose(out.u, u_l, rtol=1e-9, atol=1e-9)
        np.testing.assert_array_equal(out.escape.active, esc_l.active)
        np.testing.assert_array_equal(out.escape.activations, esc_l.activations)
        np.testing.assert_allclose(out.escape.axis, esc_l.axis, atol=1e-12)
        esc_v = out.escape
        activations = int(esc_v.activations.sum())
        q, v = advance(p, q, v, out.u, dt)
    return activations


def test_loop_agrees_through_the_collinear_escape(bench: ModuleType) -> None:
    m = make_mission()  # three UAVs, a ball on the start-target line
    p = control_params(m)
    q = np.array([v.start_m for v in m.vehicles])
    # 2500 steps of 10 ms: approach, stall, activation, passing the ball
    assert _compare(bench, p, q, np.zeros_like(q), 2500, 0.01) >= 1


@pytest.mark.parametrize("gnron", [False, True])
def test_loop_agrees_on_a_random_swarm(bench: ModuleType, gnron: bool) -> None:
    m = bench.swarm_mission(12, 40, seed=2, gnron=gnron)
    p = control_params(m)
    rng = np.random.default_rng(5)
    q = np.array([v.start_m for v in m.vehicles]) + rng.normal(0.0, 0.5, (12, 3))
    _compare(bench, p, q, rng.normal(0.0, 1.0, (12, 3)), 50, 0.02)
