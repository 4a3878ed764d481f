"""The take-off that levels off short (``--takeoff-short-m``), on the pure vehicle model."""

from __future__ import annotations

import numpy as np
import pytest

from sim_bridge.params import ARDUCOPTER_PARAMS, PX4_PARAMS, Encoding, ParamStore
from sim_bridge.physics import Physics
from sim_bridge.vehicle import Flavour, Mode, Result, Timing, Vehicle

DT = 1.0 / 250.0


def vehicle(flavour: Flavour, short_m: float) -> Vehicle:
    ph = Physics(1)
    ph.place(0, np.array([0.0, 0.0, 0.0]))
    specs = PX4_PARAMS if flavour is Flavour.PX4 else ARDUCOPTER_PARAMS
    enc = Encoding.BYTEWISE if flavour is Flavour.PX4 else Encoding.CAST
    return Vehicle(
        0, flavour, ParamStore(specs, enc), ph, Timing(boot_s=1.0), takeoff_short_m=short_m
    )


def fly(v: Vehicle, t: float, seconds: float) -> float:
    for k in range(round(seconds / DT)):
        if k % 5 == 0:
            v.update(t)
        v.phys.step(DT)
        t += DT
    return t


@pytest.mark.parametrize("flavour", [Flavour.PX4, Flavour.ARDUCOPTER])
@pytest.mark.parametrize("short_m", [0.0, 0.2])
def test_the_take_off_levels_off_short_by_the_option(flavour: Flavour, short_m: float) -> None:
    v = vehicle(flavour, short_m)
    if flavour is Flavour.ARDUCOPTER:
        assert v.set_mode(1.5, Mode.GUIDED) is Result.ACCEPTED
    assert v.arm(1.5) is Result.ACCEPTED
    assert v.takeoff(1.5, 10.0) is Result.ACCEPTED
    fly(v, 1.5, 20.0)
    assert v.height_m() == pytest.approx(10.0 - short_m, abs=0.05)
