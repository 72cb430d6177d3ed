"""Bridge wire formats: built-in CAN layouts, the DBC, calibration, UDP datagrams (pure)."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import sftb_sim.bridge
from sftb_sim.bridge.codec import (
    FRAME_LENGTHS,
    Calibration,
    CodecConfigError,
    DbcSignalCodec,
    FrameLayout,
    Reading,
    Status,
    parse_message_key,
    read_frame,
)
from sftb_sim.bridge.core import BridgeCore
from sftb_sim.bridge.daq import pack_command_datagram, parse_sample_datagram

DBC = Path(sftb_sim.bridge.__file__).parent / "sftb_rig.dbc"


@st.composite
def layouts(draw) -> FrameLayout:
    """Any valid built-in layout."""
    bits = draw(st.sampled_from(range(8, 65, 8)))
    length = draw(st.sampled_from([n for n in FRAME_LENGTHS if n >= bits // 8]))
    return FrameLayout(
        frame_id=draw(st.integers(0, 0x7FF)),
        length=length,
        byte_offset=draw(st.integers(0, length - bits // 8)),
        bits=bits,
        signed=draw(st.booleans()),
        byte_order=draw(st.sampled_from(["little", "big"])),
        scale=draw(st.sampled_from([1.0, 0.01, 1e-6, -0.5, 250.0])),
        offset=draw(st.sampled_from([0.0, -50.0, 1.5e3])),
    )


# --- built-in layouts -----------------------------------------------------------------------


@given(layouts(), st.data())
def test_layout_count_round_trip_exact(layout, data):
    lo, hi = layout.count_range
    count = data.draw(st.integers(lo, hi))
    frame = layout.encode_count(count)
    assert len(frame) == layout.length
    assert layout.decode_count(frame) == count


@given(layouts(), st.data())
def test_layout_value_round_trip_within_half_a_count(layout, data):
    lo, hi = layout.value_range
    span = min(hi - lo, 1e12)  # keep float steps well below one count
    value = data.draw(st.floats(lo, lo + span))
    decoded = layout.decode(layout.encode(value))
    assert abs(decoded - value) <= abs(layout.scale) * (0.5 + 1e-6) + 1e-9 * abs(value)


@pytest.mark.parametrize(
    ("signed", "order", "count", "field"),
    [
        (True, "little", -2, b"\xfe\xff"),
        (True, "big", -2, b"\xff\xfe"),
        (False, "little", 0x1234, b"\x34\x12"),
        (False, "big", 0x1234, b"\x12\x34"),
    ],
)
def test_layout_known_bytes(signed, order, count, field):
    layout = FrameLayout(0x10, length=4, byte_offset=1, bits=16, signed=signed, byte_order=order)
    frame = layout.encode_count(count)
    assert frame == b"\x00" + field + b"\x00"
    assert int.from_bytes(frame[1:3], order, signed=signed) == count  # independent decode


def test_layout_encode_rounds_and_clips():
    layout = FrameLayout(0x10, length=2, bits=16, signed=True, scale=0.001, offset=0.0)
    assert layout.decode(layout.encode(1.23449)) == pytest.approx(1.234)
    assert layout.decode(layout.encode(1e9)) == pytest.approx(32.767)
    assert layout.decode(layout.encode(-1e9)) == pytest.approx(-32.768)
    assert layout.value_range == pytest.approx((-32.768, 32.767))
    with pytest.raises(ValueError, match="finite"):
        layout.encode(math.nan)


def test_layout_negative_scale_range_is_ordered():
    layout = FrameLayout(0x10, length=1, bits=8, signed=False, scale=-2.0, offset=10.0)
    assert layout.value_range == (-500.0, 10.0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"bits": 12}, "bits"),
        ({"length": 2, "bits": 32}, "does not fit"),
        ({"length": 8, "byte_offset": 6, "bits": 32}, "does not fit"),
        ({"length": 65}, "length"),
        ({"length": 10, "bits": 8}, "length"),
        ({"byte_order": "middle"}, "byte_order"),
        ({"scale": 0.0}, "scale"),
        ({"scale": math.inf}, "scale"),
        ({"offset": math.nan}, "offset"),
        ({"frame_id": 0x800}, "frame_id"),
        ({"frame_id": 0x2000_0000, "extended_id": True}, "frame_id"),
    ],
)
def test_layout_rejects_bad_configuration(kwargs, match):
    kwargs = {"frame_id": 0x100, **kwargs}
    with pytest.raises(CodecConfigError, match=match):
        FrameLayout(**kwargs)


def test_extended_ids_up_to_29_bits():
    assert FrameLayout(0x1FFF_FFFF, extended_id=True).frame_id == 0x1FFF_FFFF


# --- read_frame -----------------------------------------------------------------------------


def test_read_frame_classifies():
    layout = FrameLayout(0x100, length=8, bits=32, scale=0.5)
    good = layout.encode_count(10)
    assert read_frame(layout, 0x100, False, good) == Reading(Status.OK, 5.0)
    assert read_frame(layout, 0x101, False, good).status is Status.FOREIGN
    assert read_frame(layout, 0x100, True, good).status is Status.FOREIGN
    assert read_frame(layout, 0x100, False, good[:7]).status is Status.BAD_LENGTH
    assert read_frame(layout, 0x100, False, b"", remote=True).status is Status.BAD_FRAME
    assert read_frame(layout, 0, False, b"", error=True).status is Status.ERROR_FRAME


# --- DBC ------------------------------------------------------------------------------------


def test_dbc_round_trip_and_agrees_with_cantools():
    load = DbcSignalCodec(DBC, "LoadCell", "LoadCellReading")
    command = DbcSignalCodec(DBC, "0x200", "DemandVoltage")
    assert (load.frame_id, load.length, command.frame_id, command.length) == (0x100, 8, 0x200, 4)
    assert load.value_range == (-80000.0, 80000.0)
    assert command.value_range == (-8.0, 8.0)
    db = cantools.database.load_file(str(DBC))
    frame = db.get_message_by_name("LoadCell").encode(
        {"LoadCellReading": -1234.56, "LoadCellCounter": 7, "LoadCellStatus": 0}
    )
    assert load.decode(frame) == pytest.approx(-1234.56)
    data = command.encode(1.234567)
    decoded = db.get_message_by_name("ActuatorDemand").decode(data)
    assert decoded["DemandVoltage"] == pytest.approx(1.234567)
    assert decoded["DemandEnable"] == 1  # the other signal gets its initial value
    assert command.decode(command.encode(100.0)) == pytest.approx(8.0)  # clipped to the DBC max


@given(st.floats(-8.0, 8.0))
def test_dbc_command_round_trip(value):
    command = DbcSignalCodec(DBC, "ActuatorDemand", "DemandVoltage")
    assert abs(command.decode(command.encode(value)) - value) <= 0.5e-6 + 1e-12


def test_dbc_by_frame_id_and_errors(tmp_path):
    assert DbcSignalCodec(DBC, 256, "LoadCellReading").describe().startswith("DBC message LoadCell")
    with pytest.raises(CodecConfigError, match=r"no message 'Nope'.*LoadCell"):
        DbcSignalCodec(DBC, "Nope", "X")
    with pytest.raises(CodecConfigError, match=r"no signal 'X'.*LoadCellReading"):
        DbcSignalCodec(DBC, "LoadCell", "X")
    with pytest.raises(CodecConfigError, match="cannot load"):
        DbcSignalCodec(tmp_path / "missing.dbc", "LoadCell", "LoadCellReading")
    bad = tmp_path / "bad.dbc"
    bad.write_text("this is not a DBC file\n")
    with pytest.raises(CodecConfigError, match="cannot load"):
        DbcSignalCodec(bad, "LoadCell", "LoadCellReading")


def test_dbc_wrong_length_is_bad_length():
    load = DbcSignalCodec(DBC, "LoadCell", "LoadCellReading")
    assert read_frame(load, 0x100, False, bytes(7)).status is Status.BAD_LENGTH
    assert read_frame(load, 0x100, False, bytes(9)).status is Status.BAD_LENGTH


def test_parse_message_key():
    assert parse_message_key(" 0x100 ") == 256
    assert parse_message_key("512") == 512
    assert parse_message_key("LoadCell") == "LoadCell"


# --- calibration ----------------------------------------------------------------------------


def test_calibration_both_ways():
    cal = Calibration(250.0, -120.0, -5e3, 1.5e5, 2.0, 0.5, -5.0, 5.0)
    assert cal.pressure_pa(2.0) == 380.0
    assert cal.pressure_valid(380.0)
    assert not cal.pressure_valid(1.6e5)
    assert not cal.pressure_valid(-6e3)
    assert not cal.pressure_valid(math.nan)
    assert cal.command_raw(1.0) == (2.5, False)
    assert cal.command_raw(10.0) == (5.0, True)
    assert cal.command_raw(-math.inf) == (-5.0, True)
    narrowed = cal.within((-1.0, 8.0))
    assert (narrowed.command_raw_min, narrowed.command_raw_max) == (-1.0, 5.0)
    with pytest.raises(CodecConfigError, match="does not overlap"):
        cal.within((6.0, 8.0))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"pressure_gain": 0.0}, "pressure_gain"),
        ({"command_gain": 0.0}, "command_gain"),
        ({"p_min": 1.0, "p_max": 1.0}, "p_min < p_max"),
        ({"command_raw_min": 2.0, "command_raw_max": 1.0}, "command_raw_min"),
        ({"pressure_offset": math.nan}, "pressure_offset"),
        ({"p_max": math.inf}, "p_max"),
    ],
)
def test_calibration_rejects(kwargs, match):
    with pytest.raises(CodecConfigError, match=match):
        Calibration(**kwargs)


# --- UDP datagrams --------------------------------------------------------------------------


def test_udp_datagrams_follow_the_documented_format():
    data = struct.pack("<4sId", b"SFS1", 7, -1.25)
    assert parse_sample_datagram(data, "127.0.0.1", "127.0.0.1") == Reading(Status.OK, -1.25, 7)
    assert parse_sample_datagram(data, "127.0.0.2", "127.0.0.1").status is Status.FOREIGN
    assert parse_sample_datagram(data[:-1], "127.0.0.1", "127.0.0.1").status is Status.BAD_LENGTH
    bad = struct.pack("<4sId", b"SFS2", 7, -1.25)
    assert parse_sample_datagram(bad, "127.0.0.1", "127.0.0.1").status is Status.BAD_MAGIC
    assert struct.unpack("<4sIId", pack_command_datagram(2**32 + 3, 0.5, True)) == (
        b"SFC1",
        3,
        1,
        0.5,
    )
    assert struct.unpack("<4sIId", pack_command_datagram(4, -2.0, False))[2] == 0


# --- property: garbage never becomes a published value --------------------------------------

CALIBRATION = Calibration(pressure_gain=250.0, pressure_offset=-120.0, p_min=-5e3, p_max=1.5e5)
CODECS = {
    "layout": FrameLayout(0x100, length=8, byte_offset=2, bits=24, scale=0.01),
    "layout_u64_big": FrameLayout(0x100, length=8, bits=64, signed=False, byte_order="big"),
    "dbc": DbcSignalCodec(DBC, "LoadCell", "LoadCellReading"),
}
FRAMES = st.tuples(
    st.sampled_from([0x100, 0x100, 0x101, 0x0, 0x7FF]),
    st.booleans(),
    st.binary(min_size=0, max_size=64),
    st.booleans(),
    st.booleans(),
)


def published(core: BridgeCore, reading: Reading) -> float | None:
    value = core.on_reading(reading, 0.0)
    if value is not None:
        assert math.isfinite(value)
        assert CALIBRATION.p_min <= value <= CALIBRATION.p_max
    return value


@pytest.mark.parametrize("name", sorted(CODECS))
@settings(max_examples=300)
@given(frames=st.lists(FRAMES, max_size=20))
def test_random_frames_never_publish_bad_values(name, frames):
    core = BridgeCore(CALIBRATION, 1e-3)
    codec = CODECS[name]
    n = 0
    for frame_id, ext, data, remote, error in frames:
        n += published(core, read_frame(codec, frame_id, ext, data, remote, error)) is not None
    stats = core.stats()
    assert stats["samples"] == n
    rejected = sum(stats[k] for k in ("foreign", "bad_length", "bad_frame", "error_frame"))
    rejected += stats["decode_error"] + stats["non_finite"] + stats["out_of_range"]
    assert rejected + n == len(frames)


@settings(max_examples=300)
@given(
    datagrams=st.lists(
        st.one_of(
            st.binary(max_size=40),
            st.builds(
                lambda seq, raw: struct.pack("<4sId", b"SFS1", seq, raw),
                st.integers(0, 2**32 - 1),
                st.floats(allow_nan=True, allow_infinity=True),
            ),
        ),
        max_size=20,
    )
)
def test_random_datagrams_never_publish_bad_values(datagrams):
    core = BridgeCore(CALIBRATION, 1e-3)
    for data in datagrams:
        published(core, parse_sample_datagram(data, "127.0.0.1", "127.0.0.1"))
