"""Start-up is all or nothing: the arming gate (every vehicle online, healthy, same mission)
and a failed start-up that lands the others, on the phase machine and on the runtime's view
of the bus (the mission digest, the statuses)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from companion.errors import MalformedMessage
from companion.fly.phases import Observation, Phase, PhaseMachine, Timeouts
from companion.mission import load_mission
from companion.mission.digest import mission_digest
from companion.runtime import Companion, CompanionConfig
from companion.swarm.codec import StateMsg, StatusMsg, decode_status, encode_status

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "missions" / "demo.yaml"


def healthy(t: float, **kw: object) -> Observation:
    return replace(Observation(t_s=t, connected=True, healthy=True), **kw)  # type: ignore[arg-type]


def in_gate(timeouts: Timeouts | None = None) -> PhaseMachine:
    m = PhaseMachine(is_leader=False, on_arrival="hold", timeouts=timeouts or Timeouts())
    m.update(Observation(t_s=0.0, connected=True))
    assert m.update(healthy(0.1)) is None
    assert m.phase is Phase.GATE
    return m


def test_nobody_arms_until_the_gate_opens() -> None:
    m = in_gate()
    for t in (1.0, 10.0, 30.0):
        assert m.update(healthy(t, gate_waiting="F2 offline")) is None
        assert m.phase is Phase.GATE
    assert m.update(healthy(31.0, gate_open=True)) == "arm_takeoff"
    assert m.phase is Phase.TAKEOFF


def test_a_closed_gate_times_out_on_the_ground_naming_what_it_waited_for() -> None:
    m = in_gate(Timeouts(gate_s=20.0))
    assert m.update(healthy(19.0, gate_waiting="swarm bus not connected")) is None
    assert m.update(healthy(20.2, gate_waiting="swarm bus not connected")) is None
    assert m.phase is Phase.FAILED and not m.success
    assert m.outcome == "swarm not ready to arm in time: swarm bus not connected"
    assert all(p is not Phase.TAKEOFF for _, p, _ in m.history)


def test_a_mission_mismatch_refuses_at_once_without_arming() -> None:
    m = in_gate()
    why = "F2 flies mission digest 042648f8cfe2589b, F1 0583660765006957 (demo)"
    assert m.update(healthy(1.0, start_refused=why)) is None
    assert m.phase is Phase.FAILED
    assert m.outcome == f"refused to start: {why}"


def test_a_vehicle_that_loses_its_health_in_the_gate_goes_back_to_healthy() -> None:
    m = in_gate()
    m.update(Observation(t_s=1.0, connected=True, healthy=False))
    assert m.phase is Phase.HEALTHY
    assert m.update(healthy(2.0, gate_waiting="L offline")) is None
    assert m.phase is Phase.GATE, "healthy again: back in the gate, still closed"
    assert m.update(healthy(2.1, gate_open=True)) == "arm_takeoff"


def test_a_failed_start_up_elsewhere_lands_those_in_the_air() -> None:
    why = "F2 ended its start-up (exited: takeoff failed)"
    # climbing: land
    m = in_gate()
    m.update(healthy(1.0, gate_open=True))
    assert m.update(healthy(3.0, armed=True, start_refused=why)) == "land"
    assert m.phase is Phase.LAND and m.outcome == f"refused to start: {why}"
    # the arming still under way (not yet armed): the landing supersedes it
    m = in_gate()
    m.update(healthy(1.0, gate_open=True))
    assert m.pending == "arm_takeoff"
    assert m.update(healthy(1.5, start_refused=why)) == "land"
    # hovering in offboard, waiting for the swarm: land, not hold
    m = in_gate()
    m.update(healthy(1.0, gate_open=True))
    m.update(healthy(5.0, armed=True, at_altitude=True, action_done="arm_takeoff"))
    m.update(healthy(5.1, armed=True, at_altitude=True, streaming_since_s=5.1))
    assert m.update(healthy(6.5, armed=True, at_altitude=True, streaming_since_s=5.1)) == (
        "enter_offboard"
    )
    m.update(healthy(6.6, armed=True, offboard_mode=True, action_done="enter_offboard"))
    assert m.phase is Phase.WAIT_SWARM
    assert m.update(healthy(7.0, armed=True, offboard_mode=True, start_refused=why)) == "land"
    # on the ground, in the gate: never arms
    m = in_gate()
    assert m.update(healthy(1.0, start_refused=why)) is None
    assert m.phase is Phase.FAILED


def test_a_start_up_refusal_does_not_touch_a_flying_formation() -> None:
    m = in_gate()
    m.update(healthy(1.0, gate_open=True))
    m.update(healthy(5.0, armed=True, at_altitude=True, action_done="arm_takeoff"))
    m.update(healthy(5.1, armed=True, at_altitude=True, streaming_since_s=5.1))
    m.update(healthy(6.5, armed=True, at_altitude=True, streaming_since_s=5.1))
    m.update(healthy(6.6, armed=True, offboard_mode=True, action_done="enter_offboard"))
    m.update(healthy(7.0, armed=True, offboard_mode=True, swarm_ready=True))
    assert m.phase is Phase.ASSEMBLE
    assert m.update(healthy(8.0, armed=True, offboard_mode=True, start_refused="x")) is None
    assert m.phase is Phase.ASSEMBLE


# -- the digest and the status fields -----------------------------------------------------


def test_the_digest_is_the_parsed_mission_not_its_spelling(tmp_path: Path) -> None:
    text = DEMO.read_text()
    same = tmp_path / "same.yaml"
    same.write_text("# a comment\n" + text.replace("v_max_m_s: 5.0", "v_max_m_s: 5"))
    other = tmp_path / "other.yaml"
    other.write_text(text.replace("target_m: [80.0", "target_m: [80.5"))
    d = mission_digest(load_mission(DEMO))
    assert len(d) == 16 and int(d, 16) >= 0
    assert mission_digest(load_mission(same)) == d
    assert mission_digest(load_mission(other)) != d


def test_status_carries_digest_and_health_and_old_statuses_still_decode() -> None:
    su = StatusMsg("F1", True, "gate", 12.5, digest="0583660765006957", healthy=True)
    assert decode_status(encode_status(su)) == su
    old = b'{"ver":1,"kind":"status","id":"F1","online":true,"phase":"go","t":1.0}'
    got = decode_status(old)
    assert got.digest == "" and got.healthy is False
    for bad in (b'"xyz"', b"12", b'"0583660765006957aa"', b'"0583660765O06957"'):
        with pytest.raises(MalformedMessage, match="digest"):
            decode_status(old[:-1] + b',"digest":' + bad + b"}")


# -- the runtime's gate, on its view of the bus ---------------------------------------------


class BusView:
    """What the gate reads of the swarm bus: its connection, statuses and states."""

    def __init__(self) -> None:
        self.connected = True
        self.statuses: dict[str, StatusMsg] = {}
        self.neighbours: dict[str, StateMsg] = {}


def companion(vid: str = "F1") -> tuple[Companion, BusView]:
    cfg = CompanionConfig(DEMO, vid, "udpin://127.0.0.1:14540", "mqtt://127.0.0.1:1883")
    comp = Companion(cfg)
    bus = BusView()
    comp.bus = bus  # type: ignore[assignment]
    return comp, bus


def state(vid: str) -> StateMsg:
    return StateMsg(vid, 1, 100.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), "gate", True, False, None)


def all_ready(comp: Companion, bus: BusView) -> None:
    for vid in ("L", "F2"):
        bus.statuses[vid] = StatusMsg(vid, True, "gate", 100.0, digest=comp.digest, healthy=True)
        bus.neighbours[vid] = state(vid)
        comp._seen_online.add(vid)


def test_the_gate_opens_only_with_every_vehicle_online_healthy_on_one_mission() -> None:
    comp, bus = companion()
    bus.connected = False
    assert comp._gate(100.0) == (
        False, "swarm bus not connected (broker mqtt://127.0.0.1:1883)", None
    )  # fmt: skip
    bus.connected = True
    is_open, waiting, refused = comp._gate(100.0)
    assert not is_open and waiting == "L offline, F2 offline" and refused is None
    all_ready(comp, bus)
    assert comp._gate(100.5) == (True, "", None)
    bus.statuses["F2"] = replace(bus.statuses["F2"], healthy=False, phase="healthy")
    assert comp._gate(100.5) == (False, "F2 not healthy (healthy)", None)
    bus.statuses["F2"] = replace(bus.statuses["F2"], healthy=True, digest="")
    assert comp._gate(100.5) == (False, "F2 has sent no mission digest", None)
    bus.statuses["F2"] = replace(bus.statuses["F2"], digest=comp.digest, t_s=90.0)
    assert comp._gate(100.5) == (False, "F2's status is stale", None)
    bus.statuses["F2"] = replace(bus.statuses["F2"], t_s=100.0)
    del bus.neighbours["L"]
    assert comp._gate(100.5) == (False, "no state from L", None)


def test_a_different_mission_or_a_failed_vehicle_ends_the_start_up() -> None:
    comp, bus = companion()
    all_ready(comp, bus)
    bus.statuses["F2"] = replace(bus.statuses["F2"], digest="042648f8cfe2589b")
    is_open, _, refused = comp._gate(100.5)
    assert not is_open
    assert refused == (
        f"F2 flies mission digest 042648f8cfe2589b, F1 {comp.digest} (demo): "
        "not the same mission file"
    )
    all_ready(comp, bus)
    bus.statuses["L"] = StatusMsg("L", False, "failed", None, "exited: takeoff failed: x")
    assert comp._gate(100.5) == (False, "", "L ended its start-up (exited: takeoff failed: x)")


def test_a_retained_status_of_an_earlier_run_is_waited_past_not_obeyed() -> None:
    comp, bus = companion()
    # the broker kept the last run's final statuses: offline, ended; not seen online in this run
    for vid in ("L", "F2"):
        bus.statuses[vid] = StatusMsg(vid, False, "done", None, "exited: success", digest="")
    is_open, waiting, refused = comp._gate(100.0)
    assert (is_open, refused) == (False, None)
    assert waiting == "L offline, F2 offline"
