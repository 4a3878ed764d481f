"""The pymavlink link's waits against a scripted PX4 on a real UDP socket: a late answer to an
earlier read is not a refusal, and in lockstep a wait is measured on the vehicle's clock."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from typing import Any

import pytest

from companion.errors import CommandRejected, WaitTimeout
from companion.mavlink.link import MavlinkLink
from companion.mavlink.url import parse_link_url
from tests.companion.scripted_autopilot import ScriptedPx4, scripted_px4
from tests.support import free_udp_port_range, wait_until

NAME = "MIS_TAKEOFF_ALT"


@contextlib.asynccontextmanager
async def connected(
    clock_rate: float = 1.0, **link_kw: Any
) -> AsyncIterator[tuple[MavlinkLink, ScriptedPx4]]:
    port = free_udp_port_range(1)
    url = parse_link_url(f"udpin://127.0.0.1:{port}")
    async with MavlinkLink(url, name="t", **link_kw) as link, scripted_px4(port, clock_rate) as ap:
        await link.wait_connected(20.0)
        yield link, ap


async def test_a_late_answer_to_an_earlier_read_does_not_refuse_the_set() -> None:
    held: list[tuple[str, float]] = []

    def script(msg: Any) -> list[tuple[str, float]]:
        if msg.get_type() == "PARAM_REQUEST_READ" and ap.received["PARAM_REQUEST_READ"] == 1:
            held.extend(ap.answer(msg))  # the first read's answer comes late: after the set
            return []
        if msg.get_type() == "PARAM_SET":
            out, held[:] = [*held, *ap.answer(msg)], []
            return out
        return ap.answer(msg)

    async with connected(command_timeout_s=0.3, command_retries=3) as (link, ap):
        ap.on_param = script
        assert await link.get_param(NAME) == 2.5
        assert ap.received["PARAM_REQUEST_READ"] == 2, "the first read timed out"
        await link.set_param(NAME, 30.0)  # its first answer is the old read's 2.5
        assert ap.params[NAME] == 30.0
        # set again after the stale answer (the first set's own answer may settle it first)
        await wait_until(lambda: ap.received["PARAM_SET"] == 2, 5.0, "the second PARAM_SET")


async def test_the_late_answers_of_two_timed_out_reads_do_not_refuse_the_set() -> None:
    # a busy autopilot (50 vehicles starting on one emulator) answers every read, late: both
    # reads of the old value arrive after the set, each one as its answer
    held: list[tuple[str, float]] = []

    def script(msg: Any) -> list[tuple[str, float]]:
        if msg.get_type() == "PARAM_REQUEST_READ" and ap.received["PARAM_REQUEST_READ"] <= 2:
            held.extend(ap.answer(msg))
            return []
        if msg.get_type() == "PARAM_SET" and held:
            return [held.pop()]  # each set is answered with one of the reads' old values
        return ap.answer(msg)

    async with connected(command_timeout_s=0.3, command_retries=4) as (link, ap):
        ap.on_param = script
        assert await link.get_param(NAME) == 2.5
        assert ap.received["PARAM_REQUEST_READ"] == 3, "the first two reads timed out"
        await link.set_param(NAME, 30.0)
        assert ap.params[NAME] == 30.0
        assert ap.received["PARAM_SET"] == 3, "set again after each late answer"


async def test_a_set_answered_twice_with_the_old_value_is_refused() -> None:
    def refuse(msg: Any) -> list[tuple[str, float]]:
        name = msg.param_id.rstrip("\x00")
        return [(name, ap.params[name])]  # kept its own

    async with connected(command_timeout_s=0.3, command_retries=3) as (link, ap):
        ap.on_param = refuse
        with pytest.raises(CommandRejected, match="kept 2.5"):
            await link.set_param(NAME, 30.0)
        assert ap.received["PARAM_SET"] == 2


@pytest.mark.parametrize("vehicle_clock", [True, False])
async def test_on_the_vehicle_clock_a_slowly_stepped_answer_is_waited_for(
    vehicle_clock: bool,
) -> None:
    # the vehicle's clock runs at 0.1x: its answer 0.3 s of vehicle time later is 3 s of wall
    pending: list[asyncio.Task[None]] = []

    def slow(msg: Any) -> list[tuple[str, float]]:
        answer, due = ap.answer(msg), ap.t_boot_s + 0.3

        async def later() -> None:
            await ap.wait_boot(due)
            for name, value in answer:
                ap.send_param(name, value)

        pending.append(asyncio.get_running_loop().create_task(later()))
        return []

    kw = {"command_timeout_s": 0.5, "command_retries": 20, "vehicle_clock": vehicle_clock}
    async with connected(clock_rate=0.1, **kw) as (link, ap):
        ap.on_param = slow
        try:
            assert await link.get_param(NAME) == 2.5
        finally:
            for task in pending:
                task.cancel()
        reads = ap.received["PARAM_REQUEST_READ"]
        if vehicle_clock:
            assert reads == 1, "0.3 s of vehicle time is within the 0.5 s timeout"
        else:
            assert reads > 1, "on the wall clock the read timed out and was repeated"


async def test_on_the_vehicle_clock_an_unanswered_read_times_out_in_vehicle_time() -> None:
    # the vehicle's clock runs at 10x: three 1 s timeouts pass in a third of a wall second
    async with connected(
        clock_rate=10.0, command_timeout_s=1.0, command_retries=2, vehicle_clock=True
    ) as (link, ap):
        ap.on_param = lambda msg: []
        t0 = ap.t_boot_s
        with pytest.raises(WaitTimeout, match=f"PARAM_VALUE {NAME}"):
            await link.get_param(NAME)
        assert ap.received["PARAM_REQUEST_READ"] == 3
        assert ap.t_boot_s - t0 >= 2.9, "each wait lasted its timeout of vehicle time"
