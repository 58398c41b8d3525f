"""Crazyflie micro-SD card logs: a flight written in the deck's format (``write_crazyflie``), in
every common logging setup, comes back through ``formats.read`` and ``streams.to_flights`` as it was,
to interpolation and quantisation tolerance; a log cut off at its end reads with a note; every
damaged file is a one-line DataError naming the file. Real logs (``tests/data/crazyflie/SOURCE.md``)
decode exactly as Bitcraze's own decoder reads them."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import real_log
from logflight import log_flight
from write_crazyflie import BOOT_S, EXTRA, FIXED_FREQUENCY_ID, PWM_MAX, quatcompress, write_log
from quadtcn.data import formats, streams
from quadtcn.errors import DataError
from quadtcn.data.formats import crazyflie
from quadtcn.data.formats.streammap import from_dict

# Margin over the interpolation bounds below: they are exact for the true curve, and the flight's
# second differences only estimate its curvature.
MARGIN = 1.25
FLOAT32 = float(np.finfo(np.float32).eps)


@pytest.fixture(scope="module")
def flight():
    return log_flight()


def written(tmp_path, flight, name="log00", **options):
    return write_log(tmp_path / name, flight, **options)


def resampled(path, **read_options):
    """The one flight at 100 Hz of the log at ``path``, and the Streams it came from."""
    found = formats.read(path, **read_options)
    flights, _ = streams.to_flights(found, "log", rate_hz=100)
    assert len(flights) == 1
    return flights[0], found


def rows_of(out, flight):
    """[M] rows of ``flight`` at the times of ``out`` (the log's clock starts at BOOT_S)."""
    rows = np.round((out.t - BOOT_S) / flight.dt).astype(int)
    np.testing.assert_allclose(flight.t[rows] + BOOT_S, out.t, atol=1e-9)
    return rows


def linear_bound(x, dt, step):
    """[k] how far linear interpolation across steps <= ``step`` strays from x [N, k] (sampled at
    dt): step^2 / 8 * max |x''|, with the margin and float32 storage."""
    curvature = np.abs(np.diff(x, 2, axis=0)).max(axis=0) / dt**2
    return MARGIN * step**2 / 8 * curvature + 4 * FLOAT32 * np.abs(x).max(axis=0)


def slerp_bound(euler, dt, step):
    """The same for slerp between attitudes: step^2 / 8 * max angular acceleration (rad)."""
    rot = Rotation.from_euler("ZYX", euler[:, ::-1])
    omega = (rot[:-1].inv() * rot[1:]).as_rotvec() / dt
    alpha = np.linalg.norm(np.diff(omega, axis=0), axis=1).max() / dt
    return MARGIN * step**2 / 8 * alpha + 8 * FLOAT32


def attitude_error(euler_a, euler_b):
    """[N] angle (rad) between the attitudes of two [N, 3] ZYX Euler sequences."""
    a, b = (Rotation.from_euler("ZYX", e[:, ::-1]) for e in (euler_a, euler_b))
    return (a.inv() * b).magnitude()


def assert_matches(out, flight, fixed_t, *, quantum=0.0, angle_quantum=0.0, command_unit=1.0):
    """``out`` (resampled from the log) against the original ``flight``, to interpolation tolerance
    plus the logged values' quantum (``quantum``: mm, mm/s, mrad/s; ``angle_quantum``: rad);
    commands logged as PWM, in ``command_unit`` per PWM step."""
    rows = rows_of(out, flight)
    step = float(np.diff(fixed_t).max())
    for field in ("pos", "vel", "body_rate"):
        error = np.abs(getattr(out, field) - getattr(flight, field)[rows]).max(axis=0)
        assert (error <= linear_bound(getattr(flight, field), flight.dt, step) + quantum).all(), field
    bound = slerp_bound(flight.euler, flight.dt, step) + angle_quantum
    assert attitude_error(out.euler, flight.euler[rows]).max() <= bound
    # commands are held: off by at most the change over one step, plus the PWM's rounding
    held = np.abs(np.diff(flight.u, axis=0)).max(axis=0) / flight.dt * step * PWM_MAX + 0.5
    assert (np.abs(out.u / command_unit - flight.u[rows] * PWM_MAX).max(axis=0) <= held * (1 + 1e-9)).all()


def one_line_error(call, *args, **kwargs) -> str:
    with pytest.raises(DataError) as caught:
        call(*args, **kwargs)
    message = str(caught.value)
    assert "\n" not in message
    return message


def test_round_trip(tmp_path, flight):
    log = written(tmp_path, flight)
    assert formats.detect(log.path) == "crazyflie"
    out, found = resampled(log.path)
    assert_matches(out, flight, log.fixed_t)
    assert found.command_range == (0.0, PWM_MAX)
    (name, count, rate), = found.found
    assert name.startswith("fixedFrequency (stateEstimate.qx, ") and name.endswith(", motor.m4)")  # every variable
    assert (count, rate) == (len(log.fixed_t), pytest.approx(found.channels["position"].rate_hz))
    assert any("attitude from stateEstimate.q* (quadtcn's order: " in note for note in found.notes)


def test_jittered_clock_is_interpolated(tmp_path, flight):
    log = written(tmp_path, flight)
    stream = formats.read(log.path).channels["position"]
    steps = np.diff(stream.t)
    np.testing.assert_allclose(stream.t, log.fixed_t, rtol=0, atol=1e-9)  # the logged stamps, to the us
    assert 0.005 < np.std(steps) / np.median(steps) < 0.02
    out, _ = resampled(log.path)
    rows = rows_of(out, flight)
    bound = linear_bound(flight.pos, flight.dt, float(steps.max()))
    assert (np.abs(out.pos - flight.pos[rows]).max(axis=0) <= bound).all()
    # taken as uniform (t0 + k * median step) the same samples would miss by far more
    uniform = stream.t[0] + np.arange(len(stream.t)) * np.median(steps)
    as_uniform = np.stack([np.interp(out.t, uniform, column) for column in stream.values.T], axis=1)
    assert (np.abs(as_uniform - flight.pos[rows]).max(axis=0) > 5 * bound).all()


def test_units_are_quadtcns(tmp_path, flight):
    """gyro deg/s -> rad/s; Euler degrees with the legacy (inverted) pitch -> the quaternion's attitude."""
    log = written(tmp_path, flight)
    fixed = crazyflie.decode(log.path).events[0]
    found = formats.read(log.path)
    gyro = np.stack([fixed.values[f"gyro.{a}"] for a in "xyz"], axis=1)
    np.testing.assert_allclose(found.channels["body_rate"].values, np.radians(gyro.astype(np.float64)))
    euler_map = from_dict({"streams": {"attitude": "stateEstimate.roll,stateEstimate.pitch,stateEstimate.yaw"}},
                          "euler", crazyflie.DEFAULT)
    by_euler = formats.read(log.path, stream_map=euler_map).channels["attitude"].values
    by_quat = found.channels["attitude"].values
    angle = (Rotation.from_quat(by_euler).inv() * Rotation.from_quat(by_quat)).magnitude()
    assert angle.max() < 1e3 * FLOAT32
    out, _ = resampled(log.path, stream_map=euler_map)
    assert_matches(out, flight, log.fixed_t)


def test_version_1_millisecond_clock(tmp_path, flight):
    log = written(tmp_path, flight, version=1)
    out, found = resampled(log.path)
    np.testing.assert_allclose(found.channels["attitude"].t, log.fixed_t, atol=1e-9)
    assert crazyflie.decode(log.path).version == 1
    assert len(out) > 0.9 * len(flight)


def test_event_types_and_payloads(tmp_path, flight):
    log = written(tmp_path, flight, extra=True)
    counts = {name: int((log.ids == eid).sum()) for eid, name, *_ in EXTRA}
    found = formats.read(log.path)
    assert dict((name.split()[0], count) for name, count, _ in found.found) == {
        "fixedFrequency": int((log.ids == FIXED_FREQUENCY_ID).sum()), **counts}
    assert any("also in estGyroscope" in note for note in found.notes)
    distance = next(e for e in crazyflie.decode(log.path).events if e.name == "estDistance")
    assert (distance.values["id"] == 7).all()  # a payload (uint8, float16) before the log variables
    heights = np.interp(distance.t - BOOT_S, flight.t, flight.pos[:, 2])
    np.testing.assert_allclose(distance.values["distance"], heights, rtol=1e-3, atol=1e-2)
    fast = from_dict({"streams": {"body_rate": "estGyroscope:gyro.x,gyro.y,gyro.z"}}, "fast", crazyflie.DEFAULT)
    stream = formats.read(log.path, stream_map=fast).channels["body_rate"]
    assert stream.name.startswith("estGyroscope") and len(stream.t) == counts["estGyroscope"]
    assert_matches(resampled(log.path, stream_map=fast)[0], flight, log.fixed_t)


@pytest.mark.parametrize("cut, ending", [(7, "in an incomplete event (7 bytes), without its CRC"),
                                         (0, "(after event 300) without its CRC")])
def test_a_log_cut_off_at_its_end_reads_with_a_note(tmp_path, flight, cut, ending):
    """Logging stopped mid-write (the battery unplugged): no CRC, maybe half an event; no flag needed."""
    full = written(tmp_path, flight, name="full")
    log = written(tmp_path, flight, truncate_at=full.starts[300] + cut)
    out, found = resampled(log.path)
    assert len(found.channels["position"].t) == 300
    assert found.notes[0] == (f"{log.path}: ends at byte {full.starts[300]} {'(event 301) ' if cut else ''}{ending}: "
                              "logging stopped mid-write; read the 300 whole events before it")
    assert_matches(out, flight, full.fixed_t[:300])


def _map(**streams_):
    return from_dict({"streams": streams_}, "test map", crazyflie.DEFAULT)


BAD = {
    "truncated in the header": (dict(truncate_at=lambda s: 30), "truncated at byte 30 (in the header)"),
    "CRC mismatch": (dict(corrupt_at=lambda s: s[50] + 14), "corrupted: CRC mismatch"),
    "unknown event id": (dict(corrupt_at=lambda s: s[50]), "corrupted at byte {s[50]} (event 51): unknown event id"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_files(tmp_path, flight, case):
    options, expected = BAD[case]
    starts = written(tmp_path, flight, name="full").starts
    log = written(tmp_path, flight, **{k: v(starts) if callable(v) else v for k, v in options.items()})
    message = one_line_error(formats.read, log.path)
    assert message.startswith(f"{log.path}: ") and expected.format(s=starts) in message
    if "header" not in case:
        assert "--skip-bad" in message
        kept = formats.read(log.path, skip_bad=True)  # the events up to the fault, with a note
        assert len(kept.channels["position"].t) == (len(starts) if "CRC" in case else 50)
        assert expected.format(s=starts) in kept.notes[0]


def test_a_variable_not_logged(tmp_path, flight):
    """Left out of the log: by default the channel is missing with a note (and no flight); named in a
    map, a one-line error listing what the log holds."""
    log = written(tmp_path, flight, omit=("stateEstimate.vz",))
    found = formats.read(log.path)
    assert "velocity" not in found.channels
    assert f"{log.path}: no velocity: none of stateEstimate.vx/vy/vz, stateEstimateZ.vx/vy/vz is logged" in found.notes
    assert "no stream for velocity" in one_line_error(streams.to_flights, found, "log", rate_hz=100)
    named = _map(velocity="stateEstimate.vx,stateEstimate.vy,stateEstimate.vz")
    message = one_line_error(formats.read, log.path, stream_map=named)
    assert "velocity: variable stateEstimate.vz is not in the log" in message and "stateEstimate.vy" in message


@pytest.mark.parametrize("patch, expected", [
    (lambda data: b"\x00" + data[1:], "not a Crazyflie micro-SD log"),
    (lambda data: data[:1] + b"\x03\x00" + data[3:], "unsupported Crazyflie log version 3"),
    (lambda data: data.replace(b"(f)\0", b"(z)\0", 1), "corrupted header: variable 'stateEstimate.qx(z)'"),
])
def test_bad_headers(tmp_path, flight, patch, expected):
    log = written(tmp_path, flight)
    log.path.write_bytes(patch(log.path.read_bytes()))
    assert expected in one_line_error(crazyflie.read, log.path)


@pytest.mark.parametrize("stream_map, expected", [
    (_map(attitude="estPose:locSrv.qx,locSrv.qy,locSrv.qz,locSrv.qw"), "attitude: no event type 'estPose'"),
    (_map(body_rate="gyro.x,gyro.y,range.zrange"), "body_rate: its variables are in different event types"),
    (_map(position="stateEstimate.x,stateEstimate.y"), "position from 'stateEstimate.x,stateEstimate.y': 2 variables"),
])
def test_bad_maps(tmp_path, flight, stream_map, expected):
    log = written(tmp_path, flight, extra=True)
    assert expected in one_line_error(formats.read, log.path, stream_map=stream_map)


def test_missing_channel_and_backward_clock(tmp_path, flight):
    log = written(tmp_path, flight)
    no_commands = dataclasses.replace(crazyflie.DEFAULT, streams={
        k: v for k, v in crazyflie.DEFAULT.streams.items() if k != "commands"})
    found = formats.read(log.path, stream_map=no_commands)
    assert "no stream for commands" in one_line_error(streams.to_flights, found, "log", rate_hz=100)
    backwards = written(tmp_path, flight, name="log01", backwards_at=200)
    found = formats.read(backwards.path)  # the file itself is sound
    message = one_line_error(streams.to_flights, found, "log", rate_hz=100)
    assert "clock runs backwards at sample 200" in message and str(backwards.path) in message


# ---------------------------------------------------------------- logging setups


@pytest.mark.parametrize("state, motors, attitude, commands", [
    ("euler", "pwm_pwm", "stateEstimate.roll/pitch/yaw", "pwm.m1_pwm..m4_pwm"),
    ("compressed", "pwm", "stateEstimateZ.quat", "pwm.m1..m4"),
    ("compressed", "rpm", "stateEstimateZ.quat", "rpm.m1..m4"),
])
def test_every_logging_setup_reads_with_no_map(tmp_path, flight, state, motors, attitude, commands):
    """Full or compressed state, PWM or RPM motors: each channel from the first source present, named in a note."""
    log = written(tmp_path, flight, state=state, motors=motors)
    out, found = resampled(log.path)
    notes = "\n".join(found.notes)
    assert f"attitude from {attitude} " in notes and f"commands from {commands} " in notes
    compressed = state == "compressed"
    if compressed:  # mm, mm/s and mrad/s truncated to integers; 9 bits per quaternion element
        assert "body_rate from stateEstimateZ.rate* " in notes and "position from stateEstimateZ.x/y/z " in notes
    rpm = motors == "rpm"
    assert_matches(out, flight, log.fixed_t, quantum=1e-3 if compressed else 0.0,
                   angle_quantum=5e-3 if compressed else 0.0, command_unit=2 * np.pi / 60 if rpm else 1.0)
    assert found.command_range == (0.0, PWM_MAX * (2 * np.pi / 60 if rpm else 1.0))


def test_stream_map_overrides_the_choice(tmp_path, flight):
    log = written(tmp_path, flight, state="compressed", extra=True)
    found = formats.read(log.path, stream_map=_map(body_rate="estGyroscope:gyro.x,gyro.y,gyro.z"))
    assert found.channels["body_rate"].name.startswith("estGyroscope: ")
    assert found.channels["attitude"].name == "fixedFrequency: stateEstimateZ.quat"  # the rest still chosen


@pytest.mark.parametrize("packed, quat_xyzw", [
    (0xC0000000, (0.0, 0.0, 0.0, 1.0)),  # identity: index 3 largest, the rest 0
    (0x800001FF, (0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5))),  # 90 deg yaw: z first of the two largest, w = 511
    (873 * (2**20 + 2**10 + 1), (-0.5, 0.5, 0.5, 0.5)),  # x largest and negative: all signs flipped
])
def test_quaternion_compression_known_values(packed, quat_xyzw):
    """Packed forms worked out by hand from quatcompress.h: the writer packs to them, the decoder
    unpacks them to the same rotation (q or -q)."""
    assert quatcompress(quat_xyzw) == packed
    got = crazyflie.quat_decompress(np.array([packed], dtype=np.uint32))[0]
    assert abs(abs(np.dot(got, quat_xyzw)) - 1) < 2e-3 and abs(np.linalg.norm(got) - 1) < 1e-12


def test_quaternion_compression_round_trip():
    quats = Rotation.random(500, random_state=3).as_quat()
    back = crazyflie.quat_decompress(np.array([quatcompress(q) for q in quats], dtype=np.uint32))
    assert (Rotation.from_quat(back).inv() * Rotation.from_quat(quats)).magnitude().max() < 5e-3


# ---------------------------------------------------------------- real logs (tests/data/crazyflie/SOURCE.md)


@pytest.mark.parametrize("name", ["tinympc_log00", "bitcraze_log06"])
def test_real_logs_decode_as_bitcrazes_decoder_reads_them(name):
    """Every event type, timestamp and value equal to cfusdlog.py's, stored beside the log."""
    log = crazyflie.decode(real_log("crazyflie", name))
    expected = np.load(real_log("crazyflie", f"{name}.expected.npz"))
    assert log.notes == () and log.version == 2
    events = {e.name: e for e in log.events if len(e.t)}
    assert {key.split("|")[0] for key in expected} == set(events)
    for key in expected:
        event, variable = key.split("|")
        raw = events[event].values["#t"] / 1000.0 if variable == "timestamp" else events[event].values[variable]
        np.testing.assert_array_equal(raw.astype(np.float64), expected[key], err_msg=key)


def test_real_hover_log_legacy_pitch_and_known_attitude():
    """tinympc_log00: stabilizer roll / pitch / yaw (deg, legacy pitch) at 250 Hz; no position, velocity or motors."""
    found = formats.read(real_log("crazyflie", "tinympc_log00"))
    assert sorted(found.channels) == ["attitude", "body_rate"]
    assert any("no motor outputs: none of motor.m1..m4" in note for note in found.notes)
    attitude, rates = found.channels["attitude"], found.channels["body_rate"]
    assert len(attitude.t) == 2245 and attitude.rate_hz == pytest.approx(251.9, abs=0.1)
    assert attitude.t[-1] - attitude.t[0] == pytest.approx(8.911851, abs=1e-6)
    # the first sample as logged: roll -0.2717, pitch -0.04208 (legacy: the true pitch is +0.04208), yaw 2.608 deg
    euler = Rotation.from_quat(attitude.values[:1]).as_euler("ZYX", degrees=True)[0][::-1]
    np.testing.assert_allclose(euler, [-0.2717, 0.04208, 2.608], atol=5e-4)
    # the legacy sign undone: the pitch angle's rate follows the gyro's y (positive correlation)
    pitch = Rotation.from_quat(attitude.values).as_euler("ZYX")[:, 1]
    for axis, angle in ((0, Rotation.from_quat(attitude.values).as_euler("ZYX")[:, 2]), (1, pitch)):
        assert np.corrcoef(np.gradient(angle, attitude.t), rates.values[:, axis])[0, 1] > 0.8
    assert "no stream for position, velocity, commands" in one_line_error(streams.to_flights, found, "log")


def test_real_takeoff_log_takes_each_channel_from_its_event_type():
    """bitcraze_log06: position in fixedFrequency (250 Hz), gyro only in estGyroscope (1 kHz)."""
    found = formats.read(real_log("crazyflie", "bitcraze_log06"))
    assert sorted(found.channels) == ["body_rate", "position"]
    position, rates = found.channels["position"], found.channels["body_rate"]
    assert position.name.startswith("fixedFrequency: ") and rates.name.startswith("estGyroscope: ")
    assert (len(position.t), len(rates.t)) == (1983, 7930) and rates.rate_hz == pytest.approx(1013, abs=1)
    assert position.values[:, 2].min() == pytest.approx(0.008748, abs=1e-6)  # on the ground, then up
    assert position.values[:, 2].max() == pytest.approx(0.5637, abs=1e-4)
    np.testing.assert_allclose(np.degrees(rates.values[0]), [0.1125, -0.109, -0.01067], atol=1e-4)
