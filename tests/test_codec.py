"""The register codec: every type, word order and byte order, scale, scale factors and error patterns."""

from __future__ import annotations

import itertools
import math
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.codec import (
    decode,
    decode_scale_factor,
    encode,
    garbage_words,
    is_garbage,
    pack,
    unpack,
)
from drivers.errors import DeviceMisconfigured, InvalidValue
from drivers.registermap import Register

TYPES = ["int16", "uint16", "int32", "uint32", "float32"]
ORDERS = ["big", "little"]


def reg(type_: str = "int32", *, word: str = "big", byte: str = "big", **kw: object) -> Register:
    return Register.model_validate(
        {
            "name": "x",
            "table": "holding",
            "address": 0,
            "type": type_,
            "word_order": word,
            "byte_order": byte,
            **kw,
        }
    )


@pytest.mark.parametrize(("type_", "word", "byte"), list(itertools.product(TYPES, ORDERS, ORDERS)))
@pytest.mark.parametrize("value", [0.0, 1.0, -1.0, 1234.0, -1234.0, 30000.0, -30000.0])
def test_round_trip_every_type_and_order(type_: str, word: str, byte: str, value: float) -> None:
    r = reg(type_, word=word, byte=byte)
    if type_.startswith("uint") and value < 0:
        with pytest.raises(InvalidValue):
            encode(value, r)
        return
    words = encode(value, r)
    assert len(words) == r.count
    assert all(0 <= w <= 0xFFFF for w in words)
    assert decode(words, r) == value


def test_word_and_byte_order_layout() -> None:
    value = 0x12345678
    assert pack(value, reg("uint32")) == [0x1234, 0x5678]
    assert pack(value, reg("uint32", word="little")) == [0x5678, 0x1234]
    assert pack(value, reg("uint32", byte="little")) == [0x3412, 0x7856]
    assert pack(value, reg("uint32", word="little", byte="little")) == [0x7856, 0x3412]
    assert pack(0x1234, reg("uint16", byte="little")) == [0x3412]
    # the float32 bit pattern of 1.0 is 0x3F800000
    assert pack(1.0, reg("float32")) == [0x3F80, 0x0000]
    assert pack(1.0, reg("float32", word="little")) == [0x0000, 0x3F80]


def test_negative_values_use_twos_complement() -> None:
    assert encode(-1, reg("int16")) == [0xFFFF]
    assert encode(-2, reg("int32")) == [0xFFFF, 0xFFFE]
    assert encode(-2, reg("int32", word="little")) == [0xFFFE, 0xFFFF]
    assert decode([0xFFFF, 0xFFFE], reg("int32")) == -2
    assert unpack([0xFF9C], reg("int16")) == -100


@pytest.mark.parametrize(
    ("scale", "raw", "value"),
    [(0.1, 2301, 230.1), (0.01, -87, -0.87), (0.001, 5250, 5.25), (10.0, 12, 120.0), (1.0, -4500, -4500.0)],
)
def test_scale(scale: float, raw: int, value: float) -> None:
    r = reg("int32", scale=scale)
    assert decode(pack(raw, r), r) == value  # exact decimals, not 230.10000000000002
    assert unpack(encode(value, r), r) == raw


def test_rounding_half_away_from_zero_and_range() -> None:
    r = reg("int16", scale=0.1)
    assert unpack(encode(0.25, r), r) == 3
    assert unpack(encode(-0.25, r), r) == -3
    with pytest.raises(InvalidValue):
        encode(3276.8, r)  # raw 32768 does not fit an int16
    with pytest.raises(InvalidValue):
        encode(70000, reg("uint16"))
    with pytest.raises(InvalidValue):
        encode(2.0**32, reg("uint32"))
    with pytest.raises(InvalidValue):
        encode(1e39, reg("float32"))
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(InvalidValue):
            encode(bad, r)


@given(st.integers(-(2**31) + 1, 2**31 - 2), st.sampled_from(ORDERS), st.sampled_from(ORDERS))
def test_int32_round_trip_property(raw: int, word: str, byte: str) -> None:
    r = reg("int32", word=word, byte=byte)
    assert decode(encode(raw, r), r) == raw


@given(
    st.floats(width=32, allow_nan=False, allow_infinity=False),
    st.sampled_from(ORDERS),
    st.sampled_from(ORDERS),
)
def test_float32_round_trip_property(value: float, word: str, byte: str) -> None:
    r = reg("float32", word=word, byte=byte)
    assert decode(encode(value, r), r) == value


@pytest.mark.parametrize(
    ("type_", "words"),
    [
        ("int16", [0x8000]),
        ("int16", [0x7FFF]),
        ("uint16", [0xFFFF]),
        ("int32", [0x8000, 0x0000]),
        ("int32", [0x7FFF, 0xFFFF]),
        ("uint32", [0xFFFF, 0xFFFF]),
        ("float32", [0x7FC0, 0x0000]),  # NaN
        ("float32", [0x7F80, 0x0000]),  # +inf
        ("float32", [0xFF80, 0x0000]),  # -inf
    ],
)
def test_garbage_patterns_refused(type_: str, words: list[int]) -> None:
    r = reg(type_)
    assert is_garbage(words, r)
    with pytest.raises(InvalidValue):
        decode(words, r)


@pytest.mark.parametrize(("type_", "word", "byte"), list(itertools.product(TYPES, ORDERS, ORDERS)))
def test_garbage_words_are_detected_in_every_order(type_: str, word: str, byte: str) -> None:
    r = reg(type_, word=word, byte=byte)
    assert is_garbage(garbage_words(r), r)
    with pytest.raises(InvalidValue):
        decode(garbage_words(r), r)


def test_minus_one_is_a_value_in_signed_registers_unless_listed() -> None:
    assert decode([0xFFFF], reg("int16")) == -1
    assert decode([0xFFFF, 0xFFFF], reg("int32")) == -1
    strict = reg("int16", invalid_raw=[0xFFFF, 0x8000])
    with pytest.raises(InvalidValue):
        decode([0xFFFF], strict)
    assert decode([0x7FFF], strict) == 32767


def test_bounds() -> None:
    r = reg("uint16", min=0, max=100)
    assert decode([100], r) == 100
    with pytest.raises(InvalidValue):
        decode([101], r)
    with pytest.raises(InvalidValue):
        encode(-1, r)
    with pytest.raises(InvalidValue):
        encode(100.6, r)


def test_encode_refuses_values_that_read_back_as_garbage() -> None:
    with pytest.raises(InvalidValue):
        encode(32767, reg("int16"))


def test_scale_factor() -> None:
    r = reg("int16", scale_register="x_sf")
    assert decode(pack(1234, r), r, scale_factor=-1) == 123.4
    assert decode(pack(-5, r), r, scale_factor=2) == -500
    assert unpack(encode(-500, r, scale_factor=2), r) == -5
    assert unpack(encode(123.4, r, scale_factor=-1), r) == 1234
    with pytest.raises(DeviceMisconfigured):
        decode(pack(1, r), r)
    with pytest.raises(InvalidValue):
        decode(pack(1, r), r, scale_factor=11)
    sf = reg("int16")
    assert decode_scale_factor(pack(-2, sf), sf) == -2
    with pytest.raises(InvalidValue):
        decode_scale_factor([0x8000], sf)  # not implemented
    with pytest.raises(InvalidValue):
        decode_scale_factor(pack(12, sf), sf)


def test_constant_registers() -> None:
    end = reg("uint16", constant=0xFFFF)
    assert decode([0xFFFF], end) == 0xFFFF  # the SunSpec end marker is not an error pattern here
    assert encode(0xFFFF, end) == [0xFFFF]
    with pytest.raises(InvalidValue):
        decode([1], end)


def test_wrong_word_count() -> None:
    with pytest.raises(InvalidValue):
        decode([1], reg("int32"))
    with pytest.raises(InvalidValue):
        decode([0x10000], reg("uint16"))


def test_float32_matches_struct() -> None:
    r = reg("float32")
    words = encode(230.5, r)
    assert (
        struct.unpack(">f", bytes([words[0] >> 8, words[0] & 0xFF, words[1] >> 8, words[1] & 0xFF]))[0]
        == 230.5
    )


# --- every register of every shipped map round-trips --------------------------------------------------

from drivers.registermap import load_register_map, map_names  # noqa: E402

SHIPPED = [(name, r) for name in map_names() for r in load_register_map(name).registers if r.constant is None]


@given(data=st.data())
def test_every_register_of_every_map_round_trips_whatever_the_words(data: st.DataObject) -> None:
    """Any words a device may send decode to a value that encodes back to the same words, or are refused
    as InvalidValue (an error pattern, out of the plausible bounds): never another exception."""
    name, r = data.draw(st.sampled_from(SHIPPED), label="register")
    words = data.draw(st.lists(st.integers(0, 0xFFFF), min_size=r.count, max_size=r.count), label="words")
    sf = data.draw(st.integers(-4, 4), label="scale factor") if r.scale_register is not None else None
    try:
        value = decode(words, r, sf)
    except InvalidValue:
        return
    if r.type == "float32" and value == 0.0:
        words = encode(value, r, sf)  # -0.0 and +0.0 may both encode to +0.0: compare the values
    assert encode(value, r, sf) == words, f"{name}.{r.name}"
    assert decode(encode(value, r, sf), r, sf) == value


@given(data=st.data())
def test_every_writable_register_takes_any_value_within_its_bounds(data: st.DataObject) -> None:
    name, r = data.draw(st.sampled_from([(n, r) for n, r in SHIPPED if r.writable]), label="register")
    lo = r.min if r.min is not None else -1e4
    hi = r.max if r.max is not None else 1e4
    value = data.draw(st.floats(lo, hi, allow_nan=False), label="value")
    sf = data.draw(st.integers(-2, 2), label="scale factor") if r.scale_register is not None else None
    try:
        words = encode(value, r, sf)
    except InvalidValue:  # only a value that would read back as the error pattern, or past the type
        return
    back = decode(words, r, sf)
    step = abs(r.scale) * 10.0 ** (sf or 0)
    assert abs(back - value) <= step / 2 + 1e-9 * max(1.0, abs(value)), f"{name}.{r.name}"
