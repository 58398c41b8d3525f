"""PX4 ULog reader: real .ulg files written by pyulog (``write_ulog``) come back as the flight that
went in, in quadtcn's frames; every bad file is a one-line DataError naming it."""

import dataclasses
import re
import subprocess
import sys

import numpy as np
import pytest
from logflight import log_flight
from scipy.spatial.transform import Rotation, Slerp

from quadtcn import formats, streams
from quadtcn.errors import ConfigError, DataError
from quadtcn.formats import ulog

pytest.importorskip("pyulog")
import write_ulog as W  # noqa: E402  (pyulog's writer)
FLOAT32 = float(np.finfo(np.float32).eps)


@pytest.fixture(scope="module")
def flight():
    return log_flight()


@pytest.fixture(scope="module")
def plain(flight, tmp_path_factory):
    """The default topics at their own rates; the flight's commands as PWM."""
    return W.write_ulog(flight, tmp_path_factory.mktemp("ulog") / "plain.ulg")


def resampled(path, stream_map=None, **options):
    """The one flight of a log at 100 Hz (the original's rate)."""
    flights, _ = streams.to_flights(formats.read(path, stream_map=stream_map, **options), "x", rate_hz=100)
    assert len(flights) == 1
    return flights[0]


def rotations(euler):
    return Rotation.from_quat(streams.quaternion_from_euler(euler))


def tolerance(values, dt, step):
    """Bound on twice-interpolated samples: the writer interpolates the flight (step dt), the reader
    its samples (``step``): each off by at most step^2 / 8 * max |f''|; plus float32 storage."""
    curvature = np.abs(np.diff(values, 2, axis=0)).max() / dt ** 2
    return (step ** 2 + dt ** 2) / 2 * curvature + 8 * FLOAT32 * max(1.0, np.abs(values).max())


def assert_matches(got, original, steps, channels=("euler", "pos", "vel", "body_rate", "u")):
    """``got`` (resampled from a log) equals ``original`` at its times, to interpolation tolerance.

    steps: channel -> the logged topic's sample step (s)."""
    seconds = got.t - W.BOOT_US * 1e-6
    assert original.t[0] <= seconds[0] and seconds[-1] <= original.t[-1]
    for name in set(channels) - {"euler", "u"}:
        expected = np.stack([np.interp(seconds, original.t, c) for c in getattr(original, name).T], 1)
        error = np.abs(getattr(got, name) - expected).max()
        assert error <= tolerance(getattr(original, name), original.dt, steps[name]), name
    if "euler" in channels:
        expected = Slerp(original.t, rotations(original.euler))(seconds)
        angle = (expected.inv() * rotations(got.euler)).magnitude().max()
        assert angle <= tolerance(original.euler, original.dt, steps["euler"])
    if "u" in channels:
        assert_held(got.u, original, seconds, lambda u: W.PWM[0] + (W.PWM[1] - W.PWM[0]) * u)


def assert_held(got_u, original, seconds, unit=lambda u: u, motors=slice(None)):
    """Commands are held: each is the original's latest at or before its time, or the one before
    where that time is within the stamps' jitter of a command (either may come first in the log)."""
    k = np.searchsorted(original.t, seconds, side="right") - 1
    near = (seconds - original.t[k] <= W.JITTER * original.dt)[:, None]
    now, before = (unit(original.u[i][:, motors]) for i in (k, np.maximum(k - 1, 0)))
    ok = np.isclose(got_u, now, rtol=FLOAT32, atol=0) | (near & np.isclose(got_u, before, rtol=FLOAT32, atol=0))
    assert ok.all(), f"{int((~ok).sum())} commands differ"


def steps_of(**topics):
    step = {t: 1.0 / W.RATES[t] for t in W.RATES}
    return {"euler": step[topics.get("attitude", "vehicle_attitude")],
            "pos": step[topics.get("position", "vehicle_local_position")],
            "vel": step[topics.get("velocity", "vehicle_local_position")],
            "body_rate": step[topics.get("body_rate", "vehicle_angular_velocity")]}


def with_streams(**channels):
    return dataclasses.replace(ulog.DEFAULT, name="test map", streams={**ulog.DEFAULT.streams, **channels})


def test_round_trip_equals_the_flight(plain, flight):
    got, steps = resampled(plain), steps_of()
    assert_matches(got, flight, steps)
    # the whole flight but the first ms (not every topic has started) and the slowest topic's last step
    lost = max(W.START_US.values()) * 1e-6 + max(steps.values()) + flight.dt
    assert got.t[-1] - got.t[0] >= flight.t[-1] - flight.t[0] - lost


def test_each_topic_keeps_its_own_rate_and_sample_clock(plain, flight):
    read = formats.read(plain)
    found = {name: (count, rate) for name, count, rate in read.found}
    assert set(found) == {"vehicle_attitude", "vehicle_local_position", "vehicle_angular_velocity", "actuator_outputs"}
    for topic, (count, rate) in found.items():
        assert rate == pytest.approx(W.RATES[topic], rel=W.JITTER)
        span = flight.t[-1] - flight.t[0] - W.START_US[topic] * 1e-6
        assert count == pytest.approx(int(span * W.RATES[topic]) + 1, abs=1)
    assert read.channels["body_rate"].rate_hz == pytest.approx(W.RATES["vehicle_angular_velocity"], rel=W.JITTER)
    # timestamp_sample where the topic has it (not the later timestamp); commands take timestamp
    assert "@timestamp_sample" in read.channels["attitude"].name and "@timestamp" in read.channels["commands"].name
    first = read.channels["attitude"].t[0] - W.BOOT_US * 1e-6 - W.START_US["vehicle_attitude"] * 1e-6
    assert 0 <= first <= W.JITTER / W.RATES["vehicle_attitude"]
    logged = formats.read(plain, stream_map=dataclasses.replace(ulog.DEFAULT, clock="log"))
    shift = logged.channels["attitude"].t - read.channels["attitude"].t
    np.testing.assert_allclose(shift, W.LATENCY_US * 1e-6, rtol=1e-6)
    assert any("vehicle_attitude" in line for line in streams.describe(read))


def test_ned_frd_come_out_in_quadtcn_frames(tmp_path):
    """PX4 pitch up by a (about FRD y, right) and yaw to the east; the vehicle climbing eastward,
    rolling right, pitching up and turning right (clockwise seen from above)."""
    a = 0.3
    cases = {"pitch up": ((np.cos(a / 2), 0, np.sin(a / 2), 0), np.array([np.cos(a), 0, np.sin(a)])),
             "yaw east": ((np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)), np.array([0, -1.0, 0]))}  # y is west
    for name, (q, nose) in cases.items():
        path = tmp_path / f"{name}.ulg"
        path.write_bytes(W.write_topics(W.steady(q, velocity_ned=(0, 2.0, -1.0), rate_frd=(0.1, 0.2, 0.3))))
        got = resampled(path)
        np.testing.assert_allclose(rotations(got.euler).apply([1.0, 0, 0]), np.tile(nose, (len(got), 1)), atol=1e-6)
        np.testing.assert_allclose(got.vel, np.tile([0, -2.0, 1.0], (len(got), 1)), atol=1e-6)  # west -2, up 1
        # roll right is about x forward either way; pitch up is about y left negative, turning right about z up
        np.testing.assert_allclose(got.body_rate, np.tile([0.1, -0.2, -0.3], (len(got), 1)), atol=1e-6)
        if name == "yaw east":
            assert got.euler[0, 2] == pytest.approx(-np.pi / 2)  # yaw -90 degrees from north, z up


@pytest.mark.parametrize("odometry, topics", [
    ({"vehicle_odometry": 3}, dict.fromkeys(("attitude", "position", "velocity", "body_rate"), "vehicle_odometry")),
    ({"vehicle_mocap_odometry": 1}, dict.fromkeys(("attitude", "position", "velocity"), "vehicle_mocap_odometry")),
    ({"vehicle_visual_odometry": 2}, {"position": "vehicle_visual_odometry", "velocity": "vehicle_visual_odometry"}),
], ids=["odometry body FRD velocity", "mocap NED", "visual odometry FRD world"])
def test_odometry_topics(tmp_path, flight, odometry, topics):
    path = W.write_ulog(flight, tmp_path / "odometry.ulg", odometry=odometry)
    assert_matches(resampled(path, with_streams(**topics)), flight, steps_of(**topics))


def test_actuator_motors_from_a_map_file(tmp_path, flight):
    """Normalised commands, NaN while disarmed: the topic's own range [0, 1], disarmed ends left out."""
    path = W.write_ulog(flight, tmp_path / "motors.ulg", commands="actuator_motors", disarmed_s=0.5)
    stream_map = tmp_path / "motors.toml"
    stream_map.write_text('[streams]\ncommands = "actuator_motors"\n')
    read = formats.read(path, stream_map=stream_map)
    assert read.command_range == ulog.TOPIC_RANGES["actuator_motors"]
    assert any("NaN (disarmed)" in note for note in read.notes)
    flights, _ = streams.to_flights(read, "x", rate_hz=100)
    got = flights[0]
    seconds = got.t - W.BOOT_US * 1e-6
    assert seconds[0] >= flight.t[0] + 0.5 and seconds[-1] <= flight.t[-1] - 0.5
    assert_held(got.u, flight, seconds)


def test_default_commands_are_actuator_motors_else_actuator_outputs(tmp_path, flight, plain):
    """Normalised motor commands whatever the ESC protocol (DShot logs 0..1999 in actuator_outputs);
    a log without them (PX4 before 1.13) falls back to PWM outputs, and says so."""
    motors = formats.read(W.write_ulog(flight, tmp_path / "motors.ulg", commands="actuator_motors"))
    assert motors.channels["commands"].name.startswith("actuator_motors") and motors.command_range == (0.0, 1.0)
    outputs = formats.read(plain)
    assert outputs.channels["commands"].name.startswith("actuator_outputs")
    assert outputs.command_range == ulog.TOPIC_RANGES["actuator_outputs"]
    assert any("no actuator_motors topic" in note for note in outputs.notes)


def test_instance_and_motor_order_from_the_map(tmp_path, flight):
    path = W.write_ulog(flight, tmp_path / "aux.ulg", instance=1)
    assert "actuator_outputs[1]" in [name for name, _, _ in formats.read(path).found]
    assert (formats.read(path).channels["commands"].values == 1500).all()  # instance 0: the AUX outputs
    swapped = dataclasses.replace(with_streams(commands="actuator_outputs[1]"), motors=(1, 0, 3, 2))
    got = resampled(path, swapped)
    seconds = got.t - W.BOOT_US * 1e-6
    assert_held(got.u, flight, seconds, lambda u: W.PWM[0] + (W.PWM[1] - W.PWM[0]) * u, motors=[1, 0, 3, 2])


BAD = {
    "missing topic": (dict(omit=("vehicle_angular_velocity",)), None,
                      r"no topic vehicle_angular_velocity for body_rate \(from the ulog default map\).*"
                      r"topics in the file: actuator_outputs, vehicle_attitude, vehicle_local_position$"),
    "unknown topic in the map": ({}, with_streams(attitude="vehicle_attitud"),
                                 r"no topic vehicle_attitud for attitude \(from the test map\); "
                                 r"did you mean vehicle_attitude\?"),
    "topic without the fields": ({}, with_streams(attitude="vehicle_angular_velocity"),
                                 r"topic vehicle_angular_velocity has no attitude fields \(q\[0\.\.3\]\); "
                                 r"it holds timestamp_sample"),
    "missing instance": (dict(instance=1), with_streams(commands="actuator_outputs[2]"),
                         r"topic actuator_outputs has instance\(s\) 0, 1, not 2"),
    "motors past noutputs": ({}, dataclasses.replace(ulog.DEFAULT, motors=(5, 6, 7, 8)),
                             r"actuator_outputs has 8 outputs \(noutputs\); the map's motors are \[5, 6, 7, 8\]"),
    "truncated": (dict(truncate=0.6), None, r"truncated or corrupted at byte \d+ of \d+ \(a \d+-byte message cut off"),
    "corrupted": (dict(corrupt=0.4), None, r"truncated or corrupted at byte \d+ of \d+ \(no ULog message there"),
}


@pytest.mark.parametrize("case", BAD)
def test_bad_files_are_one_line_errors(tmp_path, flight, case):
    options, stream_map, message = BAD[case]
    path = W.write_ulog(flight, tmp_path / "bad.ulg", **options)
    with pytest.raises(DataError) as error:
        formats.read(path, stream_map=stream_map)
    assert str(error.value).startswith(f"{path}: ") and "\n" not in str(error.value)
    assert re.search(message, str(error.value)), str(error.value)


def test_not_a_ulog_file_and_a_bad_topic_name(tmp_path, plain):
    path = tmp_path / "text.ulg"
    path.write_bytes(b"ULog? no: a text file long enough to look like one\n")
    with pytest.raises(DataError, match=rf"^{re.escape(str(path))}: not a ULog file"):
        formats.read(path)
    with pytest.raises(ConfigError, match=r"test map: \[streams\] attitude = 'vehicle attitude' is not a ULog topic"):
        formats.read(plain, stream_map=with_streams(attitude="vehicle attitude"))


@pytest.mark.parametrize("damage", [dict(truncate=0.6), dict(corrupt=0.6)], ids=["truncated", "corrupted"])
def test_skip_bad_reads_up_to_the_damage(tmp_path, flight, damage):
    path = W.write_ulog(flight, tmp_path / "damaged.ulg", **damage)
    read = formats.read(path, skip_bad=True)
    assert any(re.search(r"truncated or corrupted at byte \d+ .*read the data before it", n) for n in read.notes)
    got = resampled(path, skip_bad=True)
    assert_matches(got, flight, steps_of())
    # about 60 % of the flight (the topics' messages are spread evenly over the file)
    assert 0.4 < (got.t[-1] - got.t[0]) / flight.duration_s < 0.8


def test_damage_only_pyulog_sees_is_an_error_and_pyulog_stays_silent(tmp_path, flight, capfd):
    path = W.write_ulog(flight, tmp_path / "stray.ulg", stray=0.5)
    with pytest.raises(DataError, match=rf"^{re.escape(str(path))}: corrupted inside: pyulog skipped damaged "
                                        r"messages \(Warning: no subscription found for message id 999"):
        formats.read(path)
    read = formats.read(path, skip_bad=True)
    assert any("pyulog skipped damaged messages" in note for note in read.notes)
    assert capfd.readouterr() == ("", "")


def test_a_clock_that_runs_backwards_is_one_line_error(tmp_path, flight):
    path = W.write_ulog(flight, tmp_path / "backwards.ulg", backwards=("vehicle_attitude", 0.5))
    read = formats.read(path)  # the reader takes the stamps as they are; streams checks the clock
    with pytest.raises(DataError) as error:
        streams.to_flights(read, "x", rate_hz=100)
    assert re.match(rf"{re.escape(str(path))}: stream vehicle_attitude q @timestamp_sample: clock runs backwards "
                    r"at sample \d+", str(error.value)) and "\n" not in str(error.value)


def test_import_does_not_load_pyulog():
    code = "import sys, quadtcn, quadtcn.formats.ulog; assert 'pyulog' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)
