"""Property tests (hypothesis): messages round-trip; the decoder survives noise and recovers valid frames."""

from __future__ import annotations

import dataclasses
from dataclasses import fields
from enum import IntFlag
from typing import Any

import pytest
from emass.protocol.frames import MAX_ENCODED, Decoder, encode_frame, encode_message
from emass.protocol.messages import (
    ALL_MESSAGES,
    GET_PARAM_ALL,
    PARAM_SPECS,
    CoilOutputs,
    CoilRecord,
    CoilState,
    GetParam,
    Message,
    Param,
    RunScenario,
    Scenario,
    SetParam,
    Text,
    to_f32,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

_RANGES = {
    "B": (0, 0xFF),
    "b": (-0x80, 0x7F),
    "H": (0, 0xFFFF),
    "h": (-0x8000, 0x7FFF),
    "I": (0, 0xFFFF_FFFF),
}


def _field_strategy(meta: Any) -> st.SearchStrategy[Any]:
    fmt = meta["fmt"]
    if fmt == "8s":
        return st.binary(min_size=8, max_size=8)
    if fmt == "f":
        return st.floats(width=32, allow_nan=False, allow_infinity=False)
    enum = meta["enum"]
    if enum is not None:
        if issubclass(enum, IntFlag):  # any combination of the defined bits
            mask = 0
            for m in enum:
                mask |= m.value
            return st.integers(0, mask).map(lambda v, mask=mask: v & mask)
        members = [m.value for m in enum]
        return st.sampled_from(members)
    lo, hi = _RANGES[fmt]
    lo = meta["lo"] if meta["lo"] is not None else lo
    hi = meta["hi"] if meta["hi"] is not None else hi
    return st.integers(lo, hi)


def _fixed_strategy(cls: type[Message]) -> st.SearchStrategy[Message]:
    return st.fixed_dictionaries(
        {f.name: _field_strategy(f.metadata) for f in fields(cls)}  # type: ignore[arg-type]
    ).map(lambda kw: cls(**kw))


@st.composite
def _set_param(draw: st.DrawFn) -> SetParam:
    spec = PARAM_SPECS[draw(st.sampled_from(list(Param)))]
    if spec.allowed is not None:
        value = float(draw(st.sampled_from(sorted(spec.allowed))))
    else:
        value = draw(st.floats(to_f32(spec.min), to_f32(spec.max), width=32))
    return SetParam(param=spec.param, value=value)


@st.composite
def _run_scenario(draw: st.DrawFn) -> RunScenario:
    law = draw(st.sampled_from([0, 1, 2, 11, 12, 13]))
    flags = draw(st.integers(0, 1))
    scenario = draw(st.sampled_from(list(Scenario)))
    if scenario != Scenario.CUSTOM:
        return RunScenario(scenario=scenario, law=law, flags=flags)
    coils = st.lists(st.integers(0, 31), max_size=40)
    c1, c2 = draw(coils), draw(coils)
    if len(c1) + len(c2) > 64:
        c2 = c2[: 64 - len(c1)]
    return RunScenario(
        scenario=0,
        law=law,
        flags=flags,
        target1_cdeg=draw(st.integers(0, 35999)),
        target2_cdeg=draw(st.integers(0, 35999)),
        coils1=tuple(c1),
        coils2=tuple(c2),
    )


@st.composite
def _coil_state(draw: st.DrawFn) -> CoilState:
    energised = draw(st.integers(0, 0xFFFF_FFFF))
    currents = draw(
        st.lists(st.integers(-0x8000, 0x7FFF), min_size=energised.bit_count(), max_size=energised.bit_count())
    )
    return CoilState(
        draw(st.integers(0, 0xFFFF)), draw(st.integers(0, 0xFFFF_FFFF)), energised, tuple(currents)
    )


@st.composite
def _coil_record(draw: st.DrawFn) -> CoilRecord:
    """Records whose states repeat (so references are made), with masks, runs, reversed coils, currents."""
    level = draw(st.integers(0, 10000))

    def state() -> CoilOutputs:
        energised = draw(st.sampled_from([0, 0x300, 0xC00, 0x3 << 30, 1, 0x55555555, 0xFFFF_FFFF])
                         | st.integers(0, 0xFFFF_FFFF))
        negative = draw(st.sampled_from([0, energised, energised & 0x0F0F_0F0F]))
        currents = None
        if draw(st.booleans()) and energised.bit_count() <= 8:
            n = energised.bit_count()
            currents = tuple(draw(st.lists(st.integers(0, 10000), min_size=n, max_size=n)))
        return CoilOutputs(energised, negative, currents).normalised(level)

    pool = [state() for _ in range(draw(st.integers(1, 8)))]
    base = draw(st.sampled_from(pool))
    dts = st.sampled_from([0, 1, 1000, 8190, 8191, 0xFFFF_FFFF]) | st.integers(0, 0xFFFF_FFFF)
    entries: list[tuple[int, CoilOutputs]] = []
    rec = CoilRecord(draw(st.integers(0, 0xFFFF)), draw(st.integers(0, 0xFFFF)), draw(st.integers(0, 0xFFFF)),
                     draw(st.integers(0, 0xFFFF_FFFF)), level, base, ())
    for _ in range(draw(st.integers(0, 40))):
        more = (*entries, (draw(dts), draw(st.sampled_from(pool))))
        trial = CoilRecord.unchecked(rec.counter, rec.index, rec.lost, rec.t0_us, level, base, more)
        if len(trial.to_payload()) > 96:
            break
        entries = list(more)
    return dataclasses.replace(rec, entries=tuple(entries))


_TEXT = st.text(max_size=95).filter(lambda s: len(s.encode("utf-8", "surrogatepass")) <= 95)


def _message_strategy(cls: type[Message]) -> st.SearchStrategy[Message]:
    if cls is SetParam:
        return _set_param()
    if cls is RunScenario:
        return _run_scenario()
    if cls is CoilState:
        return _coil_state()
    if cls is CoilRecord:
        return _coil_record()
    if cls is Text:
        return st.builds(
            Text,
            level=st.integers(0, 3),
            text=_TEXT.filter(lambda s: not any(0xD800 <= ord(c) <= 0xDFFF for c in s)),
        )
    if cls is GetParam:
        return st.builds(GetParam, param=st.sampled_from([*list(Param), GET_PARAM_ALL]))
    return _fixed_strategy(cls)


ANY_MESSAGE = st.one_of([_message_strategy(c) for c in ALL_MESSAGES])
SEQ = st.integers(0, 0xFFFF)


@pytest.mark.parametrize("cls", ALL_MESSAGES, ids=[f"{c.NAME}-{c.DIRECTION}" for c in ALL_MESSAGES])
def test_random_messages_round_trip(cls: type[Message]) -> None:
    """Every message type separately, so each gets its own examples."""

    @settings(max_examples=60, deadline=None)
    @given(msg=_message_strategy(cls), seq=SEQ)
    def check(msg: Message, seq: int) -> None:
        _round_trip(msg, seq)

    check()


def _round_trip(msg: Message, seq: int) -> None:
    payload = msg.to_payload()
    assert len(payload) <= 96
    assert type(msg).from_payload(payload) == msg
    wire = encode_message(msg, seq)
    assert wire.endswith(b"\x00") and b"\x00" not in wire[:-1] and len(wire) <= 104
    dec = Decoder(msg.DIRECTION)
    frames = dec.feed(wire)
    assert len(frames) == 1 and dec.stats.resyncs == 0
    assert (frames[0].type, frames[0].seq, frames[0].message) == (msg.TYPE, seq, msg)
    # a decoded message re-encodes to the same bytes
    assert encode_message(frames[0].message, seq) == wire  # type: ignore[arg-type]


@SETTINGS
@given(value=st.floats(width=32, allow_nan=False))
def test_f32_fields_are_exact(value: float) -> None:
    assert to_f32(value) == value


@SETTINGS
@given(noise=st.binary(max_size=600), msgs=st.lists(st.tuples(ANY_MESSAGE, SEQ), min_size=1, max_size=6))
def test_noise_never_raises_and_frames_after_it_are_recovered(noise: bytes, msgs: list[Any]) -> None:
    for direction in ("to_host", "to_device"):
        dec = Decoder(direction)  # type: ignore[arg-type]
        dec.feed(noise)
        assert dec.pending_bytes <= MAX_ENCODED
        wanted = [(m, s) for m, s in msgs if m.DIRECTION == direction]
        frames = dec.feed(b"\x00" + b"".join(encode_message(m, s) for m, s in wanted))
        # noise may itself contain valid-looking frames only if it carries a CRC-valid frame; ours follow it
        tail = frames[len(frames) - len(wanted) :] if wanted else []
        assert [(f.message, f.seq) for f in tail] == wanted
        st_ = dec.stats
        assert st_.bytes_discarded <= st_.bytes_received


@SETTINGS
@given(
    parts=st.lists(
        st.one_of(
            st.tuples(ANY_MESSAGE, SEQ).map(lambda ms: encode_message(*ms)),
            st.binary(max_size=150),
        ),
        max_size=12,
    ),
    cuts=st.lists(st.integers(0, 2000), max_size=20),
)
def test_chunking_never_changes_the_result(parts: list[bytes], cuts: list[int]) -> None:
    wire = b"".join(parts)
    bounds = sorted({c % (len(wire) + 1) for c in cuts} | {0, len(wire)})
    for direction in ("to_host", "to_device"):
        whole = Decoder(direction)  # type: ignore[arg-type]
        ref = [(f.type, f.seq, f.payload) for f in whole.feed(wire)]
        chunked = Decoder(direction)  # type: ignore[arg-type]
        got = []
        for a, b in zip(bounds, bounds[1:], strict=False):
            got += [(f.type, f.seq, f.payload) for f in chunked.feed(wire[a:b])]
            assert chunked.pending_bytes <= MAX_ENCODED
        assert got == ref
        assert chunked.stats == whole.stats


@SETTINGS
@given(msg=ANY_MESSAGE, seq=SEQ, data=st.data())
def test_split_truncate_flip_and_recover(msg: Message, seq: int, data: st.DataObject) -> None:
    """pymavlink-style: every split point, a truncated frame, a flipped byte, garbage before a frame."""
    wire = encode_message(msg, seq)
    follower = encode_message(msg, (seq + 1) & 0xFFFF)
    for k in range(len(wire) + 1):
        dec = Decoder(msg.DIRECTION)
        frames = dec.feed(wire[:k]) + dec.feed(wire[k:])
        assert [f.seq for f in frames] == [seq]
    # truncated: bytes missing before the delimiter; never delivered as that frame, follower recovered
    cut = data.draw(st.integers(1, len(wire) - 1))
    dec = Decoder(msg.DIRECTION)
    frames = dec.feed(wire[: len(wire) - 1 - cut] + b"\x00" + follower)
    assert frames[-1].seq == (seq + 1) & 0xFFFF
    assert all(f.raw != wire for f in frames)
    # one flipped byte: the follower is always recovered; a damaged data byte is always caught
    pos = data.draw(st.integers(0, len(wire) - 2))
    flip = data.draw(st.integers(1, 255))
    bad = bytearray(wire)
    bad[pos] ^= flip
    dec = Decoder(msg.DIRECTION)
    frames = dec.feed(bytes(bad) + follower)
    assert frames and frames[-1].seq == (seq + 1) & 0xFFFF and frames[-1].message == msg
    code_positions = _cobs_code_positions(wire[:-1])
    if pos not in code_positions and bad[pos] != 0:
        assert len(frames) == 1 and dec.stats.bad_crc == 1
    # garbage (no delimiter) glued in front of a frame damages only that frame; a leading 0x00 protects it
    junk = data.draw(st.binary(min_size=1, max_size=200).map(lambda b: b.replace(b"\x00", b"\x01")))
    dec = Decoder(msg.DIRECTION)
    frames = dec.feed(junk + b"\x00" + wire)
    assert [f.seq for f in frames] == [seq] and dec.stats.resyncs == 1


def _cobs_code_positions(enc: bytes) -> set[int]:
    pos, out = 0, set()
    while pos < len(enc):
        out.add(pos)
        pos += enc[pos]
    return out


@SETTINGS
@given(
    chunks=st.lists(
        st.binary(min_size=1, max_size=300).map(lambda b: b.replace(b"\x00", b"\x07")), max_size=8
    )
)
def test_oversize_partial_never_grows_the_buffer(chunks: list[bytes]) -> None:
    dec = Decoder("to_host")
    total = 0
    for c in chunks:
        dec.feed(c)
        total += len(c)
        assert dec.pending_bytes <= MAX_ENCODED
    assert dec.stats.oversize == (1 if total > MAX_ENCODED else 0)
    assert dec.stats.bytes_discarded == (total if total > MAX_ENCODED else 0)
    # the next delimiter ends the oversize frame and a following frame decodes
    frames = dec.feed(b"\x00" + encode_frame(0x46, 1, bytes(8)))
    assert [f.seq for f in frames] == [1]
