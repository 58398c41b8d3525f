"""Crazyflie micro-SD card logs: a flight written in the deck's format (``write_crazyflie``) comes
back through ``formats.read`` and ``streams.to_flights`` as it was, to interpolation tolerance; every
bad file is a one-line DataError naming the file."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from logflight import log_flight
from write_crazyflie import BOOT_S, EXTRA, FIXED_FREQUENCY_ID, PWM_MAX, write_log
from quadtcn import formats, streams
from quadtcn.errors import DataError
from quadtcn.formats import crazyflie
from quadtcn.formats.streammap import from_dict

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


def assert_matches(out, flight, fixed_t):
    """``out`` (resampled from the log) against the original ``flight``, to interpolation tolerance."""
    rows = rows_of(out, flight)
    step = float(np.diff(fixed_t).max())
    for field in ("pos", "vel", "body_rate"):
        error = np.abs(getattr(out, field) - getattr(flight, field)[rows]).max(axis=0)
        assert (error <= linear_bound(getattr(flight, field), flight.dt, step)).all(), field
    assert attitude_error(out.euler, flight.euler[rows]).max() <= slerp_bound(flight.euler, flight.dt, step)
    # commands are held: off by at most the change over one step, plus the PWM's rounding
    held = np.abs(np.diff(flight.u, axis=0)).max(axis=0) / flight.dt * step * PWM_MAX + 0.5
    assert (np.abs(out.u - flight.u[rows] * PWM_MAX).max(axis=0) <= held).all()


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
    assert found.found == (("fixedFrequency", len(log.fixed_t), pytest.approx(found.channels["position"].rate_hz)),)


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
    assert dict((name, count) for name, count, _ in found.found) == {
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


def test_skip_bad_keeps_the_events_before(tmp_path, flight):
    full = written(tmp_path, flight, name="full")
    cut = full.starts[300] + 7
    log = written(tmp_path, flight, truncate_at=cut)
    message = one_line_error(formats.read, log.path)
    assert message == (f"{log.path}: truncated at byte {full.starts[300]} (event 301): "
                       "the last event is incomplete (7 bytes); --skip-bad (skip_bad=True) keeps the events before it")
    out, found = resampled(log.path, skip_bad=True)
    assert len(found.channels["position"].t) == 300 and "truncated" in found.notes[0]
    assert_matches(out, flight, full.fixed_t[:300])


def _map(**streams_):
    return from_dict({"streams": streams_}, "test map", crazyflie.DEFAULT)


BAD = {
    "truncated mid-event": (dict(truncate_at=lambda s: s[100] + 5), "truncated at byte {s[100]} (event 101)"),
    "truncated between events": (dict(truncate_at=lambda s: s[100]), "truncated at byte {s[100]} (after event 100)"),
    "truncated in the header": (dict(truncate_at=lambda s: 30), "truncated at byte 30 (in the header)"),
    "CRC mismatch": (dict(corrupt_at=lambda s: s[50] + 14), "corrupted: CRC mismatch"),
    "unknown event id": (dict(corrupt_at=lambda s: s[50]), "corrupted at byte {s[50]} (event 51): unknown event id"),
    "variable not logged": (dict(omit=("stateEstimate.vz",)), "velocity: variable stateEstimate.vz is not in the log"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_files(tmp_path, flight, case):
    options, expected = BAD[case]
    starts = written(tmp_path, flight, name="full").starts
    log = written(tmp_path, flight, **{k: v(starts) if callable(v) else v for k, v in options.items()})
    message = one_line_error(formats.read, log.path)
    assert message.startswith(f"{log.path}: ") and expected.format(s=starts) in message
    if "variable" in case:
        assert "stateEstimate.vy" in message  # the variables found are listed
    elif "header" not in case:
        kept = formats.read(log.path, skip_bad=True)  # the events up to the fault, with a note
        assert len(kept.channels["position"].t) == (len(starts) if "CRC" in case else 100 if "100" in expected else 50)
        assert expected.format(s=starts) in kept.notes[0]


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
