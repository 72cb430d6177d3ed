"""Bad input on every pure validator (hypothesis): rejected with a message that names the field
and the rule, valid input accepted, and a rejected update leaving the old state intact.

The ROS-level counterpart, bad input through the real nodes, is ``test_bad_input_ros.py``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml
from control_oracle import control_margins
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from sftb_controller.analysis.loops import LoopModel, closed_loop_poles
from sftb_controller.analysis.margins import MIN_GAIN_MARGIN_DB, MIN_PHASE_MARGIN_DEG
from sftb_controller.chirp import ChirpError, ChirpProfile
from sftb_controller.pi import PIConfig, PIConfigError, PIController
from sftb_controller.supervisor import (
    FAULT_NON_FINITE_MEASUREMENT,
    FAULT_NONE,
    FAULT_SAMPLE_REJECTED,
    FAULT_STAMP_ORDER,
    GainEnvelope,
    GainRejectedError,
    LoopSupervisor,
    check_gains,
)
from sftb_optimizer.cli import codesign_cli as cli
from sftb_optimizer.design.codesign import TABLE4_BOUNDS, CodesignConfig, sensitivity_ceilings
from sftb_optimizer.design.robustness import GROUPS, UncertaintySet
from sftb_sim.bridge.codec import Calibration, FrameLayout, Reading, Status, read_frame
from sftb_sim.bridge.core import BridgeCore
from sftb_sim.contracts import LOCKSTEP_MAX_IN_FLIGHT
from sftb_sim.plant import (
    FIELD_NAMES,
    ParameterError,
    PlantParameters,
    load_params_file,
)
from sftb_sim.validation import finite_float

TS = 1e-4
TS_NS = 100_000
NOMINAL = PlantParameters()
#: Anything that is not a finite real number, bools and non-numbers included.
NOT_FINITE = st.sampled_from([math.nan, math.inf, -math.inf])
NOT_A_NUMBER = st.one_of(
    st.booleans(), st.none(), st.text(max_size=5).filter(lambda s: not _parses(s)),
    st.lists(st.floats(), max_size=2), st.just({"a": 1}),
)  # fmt: skip
ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True)
FAST = settings(max_examples=60, deadline=None)


def _parses(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


# --- the shared finite-number check ---------------------------------------------------------


@FAST
@given(value=st.one_of(ANY_FLOAT, st.integers(-(10**6), 10**6)))
def test_finite_float_accepts_exactly_the_finite_numbers(value):
    if math.isfinite(value):
        assert finite_float("x", value) == float(value)
    else:
        with pytest.raises(ValueError, match=r"^x: must be finite"):
            finite_float("x", value)


@FAST
@given(value=NOT_A_NUMBER)
def test_finite_float_names_the_field_for_non_numbers_and_bools(value):
    with pytest.raises(PIConfigError, match=r"^kp: must be a real number"):
        finite_float("kp", value, PIConfigError)


# --- gains ----------------------------------------------------------------------------------


@FAST
@given(kp=st.one_of(ANY_FLOAT, NOT_A_NUMBER), ki=st.one_of(ANY_FLOAT, NOT_A_NUMBER))
def test_a_rejected_gain_pair_leaves_the_pi_law_untouched(kp, ki):
    ctrl = PIController(PIConfig(1e-7, 1e-6, TS))
    for e in (1e3, -2e3, 5e2):
        ctrl.step(e)
    before = (ctrl.config, ctrl.integral_v, ctrl.step(0.0), ctrl.integral_v)
    ctrl.reset()
    for e in (1e3, -2e3, 5e2):
        ctrl.step(e)

    def valid(v) -> bool:
        return not isinstance(v, bool) and isinstance(v, float) and math.isfinite(v) and v >= 0

    try:
        ctrl.set_gains(kp, ki)
    except PIConfigError as exc:
        assert not (valid(kp) and valid(ki))
        named = str(exc).split(":")[0]
        assert named in ("kp", "ki") and not valid({"kp": kp, "ki": ki}[named]), exc
        assert str(exc).startswith(f"{named}: must"), exc
        assert (ctrl.config, ctrl.integral_v, ctrl.step(0.0), ctrl.integral_v) == before
    else:
        assert valid(kp) and valid(ki)
        assert (ctrl.config.kp, ctrl.config.ki) == (kp, ki)


@FAST
@given(
    good=st.floats(0.0, 1e-7),
    bad=st.one_of(NOT_FINITE, st.floats(-1e3, -1e-300), st.floats(1e-2, 1e3)),
    which=st.sampled_from(["kp", "ki"]),
)
def test_a_pair_with_one_bad_gain_is_refused_naming_that_gain(good, bad, which):
    """Both gains are checked together: one bad one refuses the pair (nothing applied)."""
    kp, ki = (bad, good) if which == "kp" else (good, bad)
    if which == "ki" and 0.0 <= bad <= GainEnvelope().ki_max:
        bad = -bad - 1.0  # 1e-2 lies in ki's envelope: make it negative
        ki = bad
    with pytest.raises(GainRejectedError) as info:
        check_gains(kp, ki, GainEnvelope(), None, TS, 1)
    text = str(info.value)
    assert text.startswith(f"{which}:"), text
    rule = "finite" if not math.isfinite(bad) else ">= 0" if bad < 0 else "gain envelope"
    assert rule in text, text


@settings(max_examples=25, deadline=None)
@given(kp=st.floats(1e-9, 2e-6), ki=st.floats(1e-8, 1e-4), period=st.sampled_from([1e-4, 1e-3]))
def test_gains_are_accepted_exactly_when_the_deployed_loop_is_stable_with_margin(kp, ki, period):
    """Oracle: the closed-loop poles for stability, python-control for the margins."""
    stable = closed_loop_poles(NOMINAL, kp, ki, LoopModel("deployed", period, 1)).stable
    gm, pm = control_margins(NOMINAL, kp, ki, period)
    if stable:  # no verdict asked of the checks within a hair of a floor
        assume(abs(gm - MIN_GAIN_MARGIN_DB) > 0.01 and abs(pm - MIN_PHASE_MARGIN_DEG) > 0.05)
    good = stable and gm >= MIN_GAIN_MARGIN_DB and pm >= MIN_PHASE_MARGIN_DEG
    try:
        verdict = check_gains(kp, ki, GainEnvelope(), NOMINAL, period, 1)
    except GainRejectedError as exc:
        assert not good, exc
        why = "closed loop unstable" if not stable else "margin below the floor"
        assert str(exc).startswith(f"kp={kp:g}, ki={ki:g}: ") and why in str(exc)
        assert f"at period {period:g} s" in str(exc)
        assert "(floor 6 dB)" in str(exc) and "(floor 45 deg)" in str(exc)
    else:
        assert good and "stable at period" in verdict


@FAST
@given(values=st.lists(st.one_of(ANY_FLOAT, st.floats(0.0, 1.0)), min_size=0, max_size=6))
def test_gain_envelope_rules(values):
    ok = (
        len(values) == 4
        and all(math.isfinite(v) and v >= 0.0 for v in values)
        and values[0] <= values[1]
        and values[2] <= values[3]
    )
    try:
        env = GainEnvelope.from_list(values)
    except GainRejectedError as exc:
        assert not ok
        assert str(exc).startswith("gain_envelope"), exc
        assert any(r in str(exc) for r in ("must be [kp_min", "finite and >= 0", "min must be"))
    else:
        assert ok and env.as_list() == values


# --- plant parameters and parameter files -------------------------------------------------


NUMERIC_FIELDS = [n for n in FIELD_NAMES if n != "model"]
#: The plausible ranges (issue 13), written out from Table 1 as the oracle: a factor 1000 either
#: way (0 allowed for the dampers), the noise variance in [0, 1e12] Pa^2.
_TABLE1 = {
    "m1": 0.280, "m2": 1.700, "m3": 0.4977, "k0": 60577.0, "k12": 17512.0, "ks": 630.0,
    "kc": 1.05e9, "kt": 1e9, "b1": 100.0, "b2": 1000.0, "bt": 1.0, "cs": 0.001,
    "sensor_gain": 1.0, "sensor_pole": 0.1,
}  # fmt: skip
PLAUSIBLE = {
    **{n: (0.0 if n in ("b1", "b2", "bt") else v / 1e3, v * 1e3) for n, v in _TABLE1.items()},
    "noise_variance": (0.0, 1e12),
}


@FAST
@given(
    name=st.sampled_from(NUMERIC_FIELDS),
    value=st.one_of(ANY_FLOAT, NOT_A_NUMBER, st.integers(-5, 5)),
)
def test_a_rejected_plant_change_names_the_field_and_keeps_the_old_model(name, value):
    before = NOMINAL.replace(k12=2e4)
    non_negative = name in ("b1", "b2", "bt", "noise_variance")
    number = not isinstance(value, bool) and isinstance(value, (int, float))
    ok = number and math.isfinite(value) and (value >= 0 if non_negative else value > 0)
    low, high = PLAUSIBLE[name]
    plausible = ok and low <= value <= high
    try:
        after = before.replace(**{name: value})
    except ParameterError as exc:
        assert not plausible
        text = str(exc)
        assert text.startswith(f"{name}: must"), text
        rules = ("real number", "finite and > 0", "finite and >= 0", "must lie in [")
        assert any(r in text for r in rules), text
        if ok:  # a finite number of the right sign, outside its plausible range
            assert f"must lie in [{low:g}, {high:g}]" in text, text
        assert before == NOMINAL.replace(k12=2e4)  # frozen: the old model is intact
    else:
        assert plausible and getattr(after, name) == float(value)


@FAST
@given(
    name=st.sampled_from(NUMERIC_FIELDS),
    exponent=st.floats(-300.0, 300.0),
)
def test_plant_values_are_accepted_exactly_within_their_plausible_range(name, exponent):
    """Issue 13: a model value far from Table 1 (m1 = 1e-300, k0 = 1e300) is refused, so
    that no accepted model breaks a computation; every accepted one gives finite poles."""
    value = 10.0**exponent
    low, high = PLAUSIBLE[name]
    try:
        p = NOMINAL.replace(**{name: value})
    except ParameterError as exc:
        assert not low <= value <= high, exc
        assert str(exc).startswith(f"{name}: must lie in [{low:g}, {high:g}]"), exc
    else:
        assert low <= value <= high
        poles = closed_loop_poles(p, 5e-8, 5e-7, LoopModel("deployed", TS, 1)).poles
        assert np.all(np.isfinite(poles))


@FAST
@given(names=st.lists(st.text("abcxyz_", min_size=1, max_size=6), min_size=1, max_size=3))
def test_unknown_plant_names_are_refused_by_name(names):
    assume(not set(names) & set(FIELD_NAMES))
    with pytest.raises(ParameterError, match="unknown plant parameter") as info:
        NOMINAL.replace(**dict.fromkeys(names, 1.0))
    assert str(info.value).startswith(", ".join(sorted(set(names))))


@FAST
@given(
    name=st.sampled_from(NUMERIC_FIELDS),
    value=st.one_of(NOT_FINITE, st.floats(-1e6, -1e-3), st.sampled_from(["abc", True, None])),
)
def test_params_file_with_one_bad_value_names_it(tmp_path_factory, name, value):
    path = tmp_path_factory.mktemp("params") / "p.yaml"
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": {"m2": 1.5, name: value}}}))
    with pytest.raises(ParameterError, match=rf"^{name}: must be"):
        load_params_file(path)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("/**:\n  ros__parameters:\n    m22: 1.0\n", "m22: unknown parameter"),
        ("/**:\n  ros__parameters:\n    1: 2.0\n    foo: 1.0\n", "1, foo: unknown parameter"),
        ("/**:\n  ros__parameters: [\n", "not valid YAML"),
        ("- 1\n", "expected 'node_name: {ros__parameters"),
        ("/**:\n  ros__parameters:\n    model: rftb\n", "model: must be one of sftb"),
        ("/**:\n  ros__parameters:\n    m1: .nan\n", "m1: must be finite and > 0"),
    ],
)
def test_params_file_structure_errors_name_the_culprit(tmp_path, text, message):
    path = tmp_path / "p.yaml"
    path.write_text(text)
    with pytest.raises(ParameterError, match=message) as info:
        load_params_file(path, allowed_extra=("kp", "ki"))
    assert "\n" not in str(info.value)  # one line, for the CLIs


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        ("kp: abc", "kp: must be a real number (got 'abc')"),
        ("kp: true", "kp: must be a real number (got True)"),
        ("ki: [1, 2]", "ki: must be a real number"),
        ("kp: null", "kp: must be a real number (got None)"),
        ("kp: .nan", "kp: must be finite"),
        ("ki: -1.0", "ki: must be >= 0"),
        ("ks: 0", "ks: must be finite and > 0"),
        ("m22: 1.0", "m22: unknown parameter"),
        ("ros__parameters: [", "not valid YAML"),
    ],
)
def test_codesign_params_file_errors_exit_2_with_one_line(tmp_path, capsys, entry, message):
    """``sftb-codesign evaluate --params``: the gains of the file are checked like the plant."""
    path = tmp_path / "p.yaml"
    path.write_text(f"/**:\n  ros__parameters:\n    {entry}\n")
    assert cli.main(["evaluate", "--params", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


@FAST
@given(
    name=st.sampled_from(sorted(TABLE4_BOUNDS)),
    lo=st.one_of(st.floats(-10.0, 1e6), NOT_FINITE),
    hi=st.one_of(st.floats(-10.0, 1e6), NOT_FINITE),
)
def test_codesign_bounds_need_a_non_empty_positive_box(name, lo, hi):
    try:
        box = CodesignConfig(bounds={name: (lo, hi)}).search_box()
    except ValueError as exc:
        assert f"bounds: {name}: the search box must be finite with 0 < lower < upper" in str(exc)
    else:
        b_lo, b_hi = box[name]
        assert 0.0 < b_lo < b_hi and lo <= b_lo and b_hi <= hi  # within the given bounds


@pytest.mark.parametrize("name", ["b1", "bt"])
def test_relative_ceilings_of_an_undamped_reference_are_refused(name):
    """A reference without the damper has max |S| = 0 for it: a ceiling no design meets."""
    with pytest.raises(ValueError, match=rf"ceilings: {name}: must be finite and > 0 \(got 0"):
        sensitivity_ceilings("relative", "hz", NOMINAL.replace(**{name: 0.0}))
    with pytest.raises(ValueError, match=rf"ceilings: {name}: must be finite and > 0"):
        from sftb_optimizer.design.codesign import optimize_design

        optimize_design(
            NOMINAL, 1e-7, 1e-6, config=CodesignConfig(reference=NOMINAL.replace(**{name: 0.0}))
        )
    for scheme in ("relative", "table5"):
        assert all(c > 0 for c in sensitivity_ceilings(scheme, "hz").values())


@FAST
@given(group=st.sampled_from(sorted(GROUPS)), value=st.one_of(ANY_FLOAT, NOT_A_NUMBER))
def test_uncertainty_spreads_name_the_group(group, value):
    relative = group in ("masses", "springs")
    number = not isinstance(value, bool) and isinstance(value, (int, float))
    ok = number and (0.0 <= value < 1.0 if relative else math.isfinite(value) and value >= 1.0)
    try:
        UncertaintySet(**{group: value})
    except ValueError as exc:
        assert not ok and str(exc).startswith(f"{group}: "), exc
    else:
        assert ok


# --- chirp profiles -------------------------------------------------------------------------


@FAST
@given(
    kind=st.sampled_from(["linear", "log"]),
    f0=st.one_of(ANY_FLOAT, st.floats(-5.0, 60.0)),
    f1=st.one_of(ANY_FLOAT, st.floats(-5.0, 60.0)),
    duration=st.one_of(ANY_FLOAT, st.floats(-2.0, 2.0)),
)
def test_chirp_sweep_rules(kind, f0, f1, duration):
    ok = all(math.isfinite(v) for v in (f0, f1, duration)) and duration > 0 and 0 < f0 < f1
    try:
        ChirpProfile(kind, f0, f1, duration, 1e4)
    except ChirpError as exc:
        assert not ok
        text = str(exc)
        field = text.split(":")[0]
        assert field in ("f0_hz", "f1_hz", "duration_s"), text
        rule = {"f0_hz": ("> 0", "finite"), "f1_hz": ("> f0_hz", "finite"),
                "duration_s": ("> 0", "finite")}[field]  # fmt: skip
        assert any(r in text for r in rule), text
    else:
        assert ok


@FAST
@given(
    amplitude=st.floats(-3e8, 3e8),
    offset=st.floats(-2e8, 2e8),
    u_lim=st.tuples(st.floats(-10.0, 0.0), st.floats(0.5, 10.0)),
)
def test_chirp_reach_rule(amplitude, offset, u_lim):
    """The reference's range must lie within ``DC gain * [u_min, u_max]``."""
    gain = NOMINAL.static_gain_pa_per_v()
    profile = ChirpProfile("linear", 1.0, 50.0, 1.0, amplitude, offset)
    ok = gain * u_lim[0] <= offset - abs(amplitude) and offset + abs(amplitude) <= gain * u_lim[1]
    try:
        profile.check_reach(gain, *u_lim)
    except ChirpError as exc:
        assert not ok
        assert str(exc).startswith("amplitude_pa: the reference"), exc
        assert "exceeds the actuator's reach" in str(exc)
    else:
        assert ok


def test_chirp_reach_of_the_thesis_trial_and_bad_arguments():
    gain = NOMINAL.static_gain_pa_per_v()
    assert gain == pytest.approx(1.358e7, rel=1e-3)
    ChirpProfile().check_reach(gain, -10.0, 10.0)  # 52 kPa of 136 MPa
    with pytest.raises(ChirpError, match=r"amplitude_pa: .* exceeds the actuator's reach"):
        ChirpProfile(amplitude_pa=2e8).check_reach(gain, -10.0, 10.0)
    with pytest.raises(ChirpError, match="amplitude_pa"):  # a negative-only actuator
        ChirpProfile(amplitude_pa=1e3, offset_pa=2e3).check_reach(gain, -10.0, 0.0)
    with pytest.raises(ChirpError, match="dc_gain_pa_per_v: must be non-zero"):
        ChirpProfile().check_reach(0.0, -10.0, 10.0)
    with pytest.raises(ChirpError, match="dc_gain_pa_per_v: must be finite"):
        ChirpProfile().check_reach(math.nan, -10.0, 10.0)
    with pytest.raises(ChirpError, match="u_min_v: must be < u_max_v"):
        ChirpProfile().check_reach(gain, 1.0, 1.0)


# --- samples --------------------------------------------------------------------------------


#: One incoming sample: the step index it claims (relative to the previous), and a pressure.
EVENTS = st.lists(
    st.tuples(
        st.sampled_from(["next", "next", "next", "same", "skip", "back", "zero"]),
        st.one_of(st.floats(-1e5, 1e5), NOT_FINITE),
    ),
    max_size=40,
)


@settings(max_examples=150, deadline=None)
@given(events=EVENTS, lockstep=st.booleans())
def test_samples_never_give_a_bad_command_and_bad_ones_change_nothing(events, lockstep):
    sup = LoopSupervisor(PIConfig(1e-7, 1e-6, TS), lockstep=lockstep)
    sup.setpoint_pa = 1e4
    newest = None  # newest stamp answered in order
    recent: dict[int, object] = {}  # the latest stepped answers, by stamp
    rejected = False  # a dropped sample is reported with the next stepped answer
    for move, pressure in events:
        k = 0 if newest is None else newest // TS_NS
        k = {"next": k + 1, "same": k, "skip": k + 3, "back": max(k - 2, 1), "zero": 0}[move]
        stamp = k * TS_NS
        integral = sup.pi.integral_v
        out = sup.on_sample(stamp, pressure)
        if (
            stamp == 0
            and newest is not None
            and not (stamp in recent and recent[stamp].measurement_pa == pressure)
            and not (newest == 0 and stamp not in recent)
        ):
            # no trial handshake: a stamp-0 sample is dropped, the law untouched (issue 13),
            # unless stamp 0 is still the newest and its answer was a fault (sent again)
            assert out is None and sup.pi.integral_v == integral
            rejected = True
            continue
        assert math.isfinite(out.command_v) and out.stamp_ns == stamp
        if stamp in recent and recent[stamp].measurement_pa == pressure:
            assert out == recent[stamp]  # retransmission: the same answer, the law not stepped
            assert sup.pi.integral_v == integral
            continue
        if not math.isfinite(pressure):
            assert out.safe and out.fault_code == FAULT_NON_FINITE_MEASUREMENT
            assert "not finite" in out.fault_text and sup.pi.integral_v == integral
            newest = stamp
            continue
        if stamp > 0 and newest is not None and (stamp < newest or stamp in recent):
            assert (
                out.safe and out.fault_code == FAULT_STAMP_ORDER and sup.pi.integral_v == integral
            )
            what = "went backwards" if stamp < newest else "repeated with another value"
            assert what in out.fault_text
            continue
        assert not out.safe
        skipped = newest is not None and stamp > newest + TS_NS
        if rejected:
            assert out.fault_code == FAULT_SAMPLE_REJECTED and "stamped 0" in out.fault_text
            rejected = False
        elif lockstep and skipped:
            gap = (stamp - newest) // TS_NS - 1
            assert out.fault_code == FAULT_STAMP_ORDER
            assert f"measurement stamp skipped {gap} sample(s)" in out.fault_text
        else:
            assert out.fault_code == FAULT_NONE and out.fault_text == ""
        newest, recent[stamp] = stamp, out
        if len(recent) > LOCKSTEP_MAX_IN_FLIGHT:
            del recent[min(recent)]


def test_a_gap_is_flagged_once_and_the_loop_goes_on():
    sup = LoopSupervisor(PIConfig(1e-7, 1e-6, TS), lockstep=True)
    sup.setpoint_pa = 1e4
    assert sup.on_sample(0, 0.0).fault_code == FAULT_NONE
    gap = sup.on_sample(3 * TS_NS, 0.0)
    assert gap.fault_code == FAULT_STAMP_ORDER and not gap.safe and gap.command_v != 0.0
    assert "skipped 2 sample(s)" in gap.fault_text
    assert sup.on_sample(4 * TS_NS, 0.0).fault_code == FAULT_NONE
    sup.on_sample(5 * TS_NS, math.nan)  # a bad sample is answered: no gap after it
    assert sup.on_sample(6 * TS_NS, 0.0).fault_code == FAULT_NONE
    realtime = LoopSupervisor(PIConfig(1e-7, 1e-6, TS))
    realtime.on_sample(0, 0.0)
    assert realtime.on_sample(7 * TS_NS, 0.0).fault_code == FAULT_NONE  # jitter, not a fault


# --- CAN frames: bit errors and bursts --------------------------------------------------------

LAYOUT = FrameLayout(0x100, length=8, byte_offset=2, bits=24, scale=0.01)
CAL = Calibration(pressure_gain=250.0, pressure_offset=-120.0, p_min=-5e3, p_max=1.5e5)


@settings(max_examples=200, deadline=None)
@given(raw=st.floats(-5.0, 50.0), bit=st.integers(0, 63))
def test_a_bit_error_in_the_payload_never_publishes_a_bad_value(raw, bit):
    """CAN's own CRC turns most bit errors into error frames; one that gets through changes
    the count: the bridge publishes it only when it is still a valid pressure, and a flip
    outside the signal's bytes changes nothing."""
    core = BridgeCore(CAL, 1e-3)
    frame = bytearray(LAYOUT.encode(raw))
    clean = core.on_reading(read_frame(LAYOUT, 0x100, False, bytes(frame)), 0.0)
    frame[bit // 8] ^= 1 << (bit % 8)
    value = core.on_reading(read_frame(LAYOUT, 0x100, False, bytes(frame)), 0.0)
    if value is not None:
        assert math.isfinite(value) and CAL.p_min <= value <= CAL.p_max
    if not 2 <= bit // 8 < 5:
        assert value == clean
    stats = core.stats()
    assert stats["samples"] + stats["out_of_range"] == 2


@settings(max_examples=50, deadline=None)
@given(
    burst=st.lists(
        st.one_of(
            st.floats(-5.0, 50.0).map(lambda r: ("ok", r)),
            st.sampled_from([("id", 0x101), ("len", 7), ("err", 0)]),
        ),
        min_size=1,
        max_size=200,
    )
)
def test_a_burst_of_frames_is_decoded_frame_by_frame(burst):
    """Frames arriving together (a queue drained at once) are each judged on their own: the
    valid ones are published in order, the others counted, the watchdog not tripped."""
    core = BridgeCore(CAL, 1e-3, rig_watchdog_periods=10, start_s=0.0)
    published, expected = [], []
    for kind, value in burst:
        if kind == "ok":
            data = LAYOUT.encode(value)
            reading = read_frame(LAYOUT, 0x100, False, data)
            want = CAL.pressure_pa(LAYOUT.decode(data))
            expected.append(want if CAL.pressure_valid(want) else None)
        elif kind == "id":
            reading = read_frame(LAYOUT, value, False, LAYOUT.encode(1.0))
        elif kind == "len":
            reading = read_frame(LAYOUT, 0x100, False, LAYOUT.encode(1.0)[:value])
        else:
            reading = read_frame(LAYOUT, 0x100, False, b"", error=True)
        got = core.on_reading(reading, 0.005)
        if kind == "ok":
            published.append(got)
        else:
            assert got is None and reading.status in (
                Status.FOREIGN, Status.BAD_LENGTH, Status.ERROR_FRAME,
            )  # fmt: skip
    assert published == expected
    stats = core.stats()
    assert stats["foreign"] == sum(k == "id" for k, _ in burst)
    assert stats["bad_length"] == sum(k == "len" for k, _ in burst)
    assert stats["error_frame"] == sum(k == "err" for k, _ in burst)
    if any(v is not None for v in expected):
        assert core.check(0.006) is None and not core.faults


def test_an_ok_reading_without_a_value_is_not_published():
    core = BridgeCore(CAL, 1e-3)
    assert core.on_reading(Reading(Status.OK), 0.0) is None  # raw NaN unless decoded
    assert core.stats()["non_finite"] == 1
