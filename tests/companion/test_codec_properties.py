"""Property tests: no input makes a swarm decoder raise anything but MalformedMessage."""

from __future__ import annotations

import json
import os

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.errors import MalformedMessage
from companion.swarm import codec

DECODERS = (codec.decode_state, codec.decode_status, codec.decode_command)
# 10,000 generated inputs in all (IAPF_FUZZ_EXAMPLES scales it), each one given to every decoder
EXAMPLES = int(os.environ.get("IAPF_FUZZ_EXAMPLES", "10000"))


def _settings(share: float) -> settings:
    return settings(
        max_examples=max(1, int(EXAMPLES * share)),
        deadline=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )


scalars = (
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.sampled_from([10**400, -(10**400), 2**63])
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=80)
)
values = (
    scalars
    | st.lists(scalars, max_size=4)
    | st.dictionaries(st.text(max_size=4), scalars, max_size=3)
)
FIELDS = ("id", "seq", "t", "q", "v", "phase", "healthy", "esc", "axis", "a", "qr", "vr",
          "online", "detail", "in_slot", "obstructed", "cmd", "from", "ra", "clk",
          "dly")  # fmt: skip
messages = st.fixed_dictionaries(
    {
        "ver": st.sampled_from([1, 1, 1, 2, "1", None]),
        "kind": st.sampled_from(["state", "status", "cmd", "x"]),
    },
    optional=dict.fromkeys(FIELDS, values),
)
VALID = [
    codec.encode_state(
        codec.StateMsg("L", 3, 1.5, (1.0, 2.0, 3.0), (0.0, 0.1, 0.0), "go", True, True,
                       (0.0, 0.0, 1.0), (0.1, 0.0, 0.0), (1.0, 2.0, 3.0), (0.0, 0.1, 0.0))
    ),
    codec.encode_status(codec.StatusMsg("F1", True, "go", 2.0, "ok", in_slot=True,
                                        clocks=(("L", 0.41), ("F2", -0.02)), delay_s=0.25)),
    codec.encode_command(codec.CommandMsg("land", "operator", 3.0)),
]  # fmt: skip


def _check(payload: bytes) -> None:
    for decode in DECODERS:
        try:
            decode(payload)
        except MalformedMessage as exc:
            assert exc.reason in ("invalid", "not_json", "too_large", "too_deep")
            assert len(str(exc)) < 300, "an error message never carries the whole payload"


@pytest.mark.timeout(900)
@_settings(0.4)
@given(st.binary(max_size=6000))
def test_random_bytes_never_crash_a_decoder(payload: bytes) -> None:
    _check(payload)


@pytest.mark.timeout(900)
@_settings(0.3)
@given(messages)
def test_message_shaped_json_never_crashes_a_decoder(obj: dict[str, object]) -> None:
    _check(json.dumps(obj).encode())


@pytest.mark.timeout(900)
@_settings(0.3)
@given(
    st.sampled_from(VALID),
    st.lists(st.tuples(st.integers(0, 600), st.integers(0, 3), st.binary(max_size=6)), max_size=6),
)
def test_mutated_messages_never_crash_a_decoder(
    valid: bytes, edits: list[tuple[int, int, bytes]]
) -> None:
    b = bytearray(valid)
    for at, cut, new in edits:
        at = min(at, len(b))
        b[at : at + cut] = new
    _check(bytes(b))


@settings(max_examples=300, deadline=None)
@given(
    st.sampled_from([b"[", b"{", b'{"a":', b'[{"b":']),
    st.integers(min_value=4, max_value=200_000),
)
def test_deep_nesting_is_refused_before_parsing(opener: bytes, depth: int) -> None:
    payload = opener * depth
    for decode in DECODERS:
        with pytest.raises(MalformedMessage) as info:
            decode(payload)
        assert info.value.reason in ("too_deep", "too_large")


def test_brackets_inside_strings_do_not_count_as_nesting() -> None:
    s = codec.StatusMsg("L", True, "go", 1.0, detail="[[[[[[{{{{" * 10 + '\\"[[')
    assert codec.decode_status(codec.encode_status(s)) == s


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"[" * 100_000, "too_large"),
        (b"[" * 4000, "too_deep"),
        (b"\xff\xfe", "not_json"),
        (b'{"ver":1,"kind":"state","t":NaN}', "not_json"),
        (b'{"ver":1,"kind":"state","id":"L","seq":1,"t":1' + b"0" * 400 + b"}", "invalid"),
    ],
)
def test_each_refusal_names_its_reason(payload: bytes, reason: str) -> None:
    with pytest.raises(MalformedMessage) as info:
        codec.decode_state(payload)
    assert info.value.reason == reason


@settings(max_examples=500, deadline=None)
@given(
    st.tuples(*[st.floats(-1e6, 1e6)] * 3),
    st.floats(0, 1e10),
    st.integers(0, 2**62),
    st.text(max_size=64),
)
def test_state_round_trips(q: tuple[float, float, float], t: float, seq: int, phase: str) -> None:
    m = codec.StateMsg("F1", seq, t, q, (0.0, 1.0, 2.0), phase, True, False, None)
    back = codec.decode_state(codec.encode_state(m))
    assert back.t_s == t and back.seq == seq and back.phase == phase
    assert all(abs(a - b) <= 5e-5 for a, b in zip(back.q_m, q, strict=True))


def test_a_status_carries_the_clocks_its_sender_measures() -> None:
    m = codec.StatusMsg("F1", True, "go", 2.0, clocks=(("L", 0.4123), ("F2", -1.5)), delay_s=0.25)
    back = codec.decode_status(codec.encode_status(m))
    assert back.clocks == m.clocks and back.delay_s == 0.25
    assert (
        codec.decode_status(codec.encode_status(codec.StatusMsg("F1", True, "go", 2.0))).clocks
        == ()
    )
    body = codec.status_body(m)
    for clk, dly, field in (
        ({"L": 1e7}, 0.0, "clk"), ({"L": "x"}, 0.0, "clk"), ([1, 2], 0.0, "clk"),
        ({f"V{k}": 0.0 for k in range(codec.MAX_CLOCKS + 1)}, 0.0, "clk"), ({}, -1.0, "dly"),
    ):  # fmt: skip
        with pytest.raises(MalformedMessage, match=f"^{field}: expected"):
            codec.decode_status(codec.dumps({**body, "clk": clk, "dly": dly}))
