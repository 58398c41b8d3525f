"""PX4 ULog reader: real .ulg files written by pyulog (``write_ulog``) come back as the flight that
went in, in quadtcn's frames; every bad file is a one-line DataError naming it."""

import dataclasses
import re
import struct
import subprocess
import sys

import numpy as np
import pytest
from conftest import real_log
from logflight import log_flight
from scipy.spatial.transform import Rotation, Slerp

from quadtcn.data import formats, streams
from quadtcn.errors import ConfigError, DataError
from quadtcn.data.formats import ulog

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
    """The motors' instance is found from the data (instance 0 holds AUX outputs at 1500); a map
    naming an instance takes it, and its motor order."""
    path = W.write_ulog(flight, tmp_path / "aux.ulg", instance=1)
    read = formats.read(path)
    assert "actuator_outputs[1]" in [name for name, _, _ in read.found]
    assert read.channels["commands"].name.startswith("actuator_outputs[1] ")
    assert any("the motors are instance 1 (its outputs 0, 1, 2, 3 move)" in note for note in read.notes)
    aux = formats.read(path, stream_map=with_streams(commands="actuator_outputs[0]"))
    assert (aux.channels["commands"].values == 1500).all()
    swapped = dataclasses.replace(with_streams(commands="actuator_outputs[1]"), motors=(1, 0, 3, 2))
    got = resampled(path, swapped)
    seconds = got.t - W.BOOT_US * 1e-6
    assert_held(got.u, flight, seconds, lambda u: W.PWM[0] + (W.PWM[1] - W.PWM[0]) * u, motors=[1, 0, 3, 2])


BAD = {
    "missing topic named by the map": (dict(omit=("vehicle_angular_velocity",)), with_streams(body_rate="vehicle_rates"),
                                       r"no topic vehicle_rates for body_rate \(from the test map\)"),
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


def test_skip_bad_reads_up_to_the_damage(tmp_path, flight):
    path = W.write_ulog(flight, tmp_path / "damaged.ulg", corrupt=0.6)
    read = formats.read(path, skip_bad=True)
    assert any(re.search(r"truncated or corrupted at byte \d+ .*read the \d+ bytes before it", n) for n in read.notes)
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
    code = "import sys, quadtcn, quadtcn.data.formats.ulog; assert 'pyulog' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


# ---------------------------------------------------------------- firmware versions


def _v18(rates: str):
    """A steady PX4 log before v1.10: no vehicle_angular_velocity; the body rates (0.1, 0.2, 0.3)
    rad/s FRD in vehicle_attitude's rollspeed.. ("attitude") or only the gyro's ("gyro")."""
    topics = [t for t in W.steady((1.0, 0, 0, 0), (0, 0, 0), (0.1, 0.2, 0.3)) if t[0] != "vehicle_angular_velocity"]
    attitude = topics[0][2]
    if rates == "attitude":
        del attitude["timestamp_sample"]  # not in the v1.8 layout
        attitude.update(dict(zip(("rollspeed", "pitchspeed", "yawspeed"), np.tile([[0.1], [0.2], [0.3]], len(attitude["timestamp"])))))
        return W.write_topics(topics, formats={"vehicle_attitude": W.V18_ATTITUDE})
    t = np.arange(250) * 4000 + W.BOOT_US
    gyro = {"timestamp": t, **{f"gyro_rad[{i}]": np.full(len(t), x) for i, x in enumerate((0.1, 0.2, 0.3))}}
    return W.write_topics(topics + [("sensor_combined", 0, gyro)])


@pytest.mark.parametrize("rates, topic", [("attitude", "vehicle_attitude rollspeed pitchspeed yawspeed"),
                                          ("gyro", "sensor_combined gyro_rad[0..2]")])
def test_body_rate_before_v1_10_from_the_best_source_present(tmp_path, rates, topic):
    path = tmp_path / "v18.ulg"
    path.write_bytes(_v18(rates))
    read = formats.read(path)
    assert read.channels["body_rate"].name.startswith(topic)
    assert any(f"no vehicle_angular_velocity topic (PX4 before v1.10): body_rate from {topic}" in n for n in read.notes)
    np.testing.assert_allclose(read.channels["body_rate"].values, [[0.1, -0.2, -0.3]] * len(read.channels["body_rate"].t),
                               atol=1e-6)


def test_a_map_overrides_the_body_rate_choice(tmp_path):
    path = tmp_path / "v18.ulg"
    path.write_bytes(_v18("attitude"))
    with pytest.raises(DataError, match=r"no topic sensor_combined for body_rate \(from the test map\)"):
        formats.read(path, stream_map=with_streams(body_rate="sensor_combined"))


def _outputs(pwm_of_time):
    """actuator_outputs columns at 100 Hz over 2 s, outputs 0..3 from pwm_of_time(t s)."""
    t = W.BOOT_US + np.arange(200) * 10_000
    pwm = pwm_of_time((t - W.BOOT_US) * 1e-6)
    return {"timestamp": t, "noutputs": np.full(len(t), 8), **{f"output[{i}]": pwm for i in range(4)}}


def test_the_motors_instance_follows_the_thrust_demand(tmp_path):
    """Two instances move (motors on 1, a camera gimbal's servos on 0): the one that follows
    actuator_controls_0 thrust is the motors'; PWM range from PWM_AUX_MIN / PWM_AUX_MAX."""
    thrust = lambda s: 0.5 + 0.3 * np.sin(2 * np.pi * s)  # noqa: E731
    topics = [t for t in W.steady((1.0, 0, 0, 0), (0, 0, 0), (0, 0, 0), seconds=2.0) if t[0] != "actuator_outputs"]
    controls = _outputs(thrust)
    controls = {"timestamp": controls["timestamp"], "control[3]": thrust((controls["timestamp"] - W.BOOT_US) * 1e-6)}
    topics += [("actuator_outputs", 0, _outputs(lambda s: 1500 + 300 * np.cos(2 * np.pi * s))),
               ("actuator_outputs", 1, _outputs(lambda s: 1100 + 800 * thrust(s))), ("actuator_controls_0", 0, controls)]
    path = tmp_path / "two.ulg"
    path.write_bytes(W.write_topics(topics, parameters={"PWM_AUX_MIN": 1100, "PWM_AUX_MAX": 1900,
                                                        "PWM_MIN": 1000, "PWM_MAX": 2000}))
    read = formats.read(path)
    assert read.channels["commands"].name.startswith("actuator_outputs[1] ")
    assert any("instance 1 (its outputs 0, 1, 2, 3 move, following the thrust demand (actuator_controls_0 "
               "control[3]) with r = 1.00)" in n for n in read.notes), read.notes
    assert read.command_range == (1100.0, 1900.0)


@pytest.mark.parametrize("parameters, pwm, expected", [
    ({"PWM_MIN": 1075, "PWM_MAX": 1950}, 1500.0, (1075.0, 1950.0)),
    ({f"PWM_MAIN_{e}{i}": v for i in range(1, 5) for e, v in (("MIN", 1100), ("MAX", 1940))}, 1500.0, (1100.0, 1940.0)),
    ({"DSHOT_CONFIG": 600}, 1200.0, (1.0, 1999.0)),
    ({"UAVCAN_ENABLE": 3, "UAVCAN_EC_MAX": 8191}, 4000.0, (1.0, 8191.0)),
    ({}, 0.5, (0.0, 1.0)),
], ids=["PWM before v1.13", "PWM v1.13+", "DShot", "UAVCAN raw", "normalised"])
def test_output_range_from_the_values_and_parameters(tmp_path, parameters, pwm, expected):
    path = tmp_path / "range.ulg"
    path.write_bytes(W.write_topics(W.steady((1.0, 0, 0, 0), (0, 0, 0), (0, 0, 0), pwm=pwm), parameters=parameters))
    assert formats.read(path).command_range == expected
    given = dataclasses.replace(ulog.DEFAULT, command_range=(900.0, 2100.0))  # a map's range wins
    assert formats.read(path, stream_map=given).command_range == (900.0, 2100.0)


# ---------------------------------------------------------------- real firmware logs (tests/data/ulog/SOURCE.md)


def euler_of(stream, k=0):
    """quadtcn's roll, pitch, yaw (rad) of an attitude stream's k-th sample."""
    return Rotation.from_quat(stream.values[k]).as_euler("ZYX")[::-1]


def test_real_px4_v1_8_bench_log_loads_with_no_flag():
    """PX4FMU-v4pro before v1.10 (pyulog's sample_appended_multiple.ulg): rates from vehicle_attitude,
    two actuator_outputs instances, none moving (disarmed on the bench): instance 0, range from PWM_MIN/MAX."""
    read = formats.read(real_log("ulog", "sample_appended_multiple.ulg"))
    assert read.channels["body_rate"].name.startswith("vehicle_attitude rollspeed pitchspeed yawspeed")
    assert any("body_rate from vehicle_attitude" in n for n in read.notes)
    assert read.channels["commands"].name.startswith("actuator_outputs output[0..3]")
    assert (read.channels["commands"].values == 900).all()  # PWM_DISARMED
    assert any("no instance's motor outputs move: instance 0" in n for n in read.notes)
    assert read.command_range == (1075.0, 1950.0)
    attitude = read.channels["attitude"]
    assert attitude.t[0] == pytest.approx(12.263164) and len(attitude.t) == 306
    assert attitude.t[-1] - attitude.t[0] == pytest.approx(9.60964, abs=1e-5)
    np.testing.assert_allclose(euler_of(attitude), [-0.0307213, -0.0544199, -1.4034477], atol=1e-6)
    np.testing.assert_allclose(read.channels["body_rate"].values[0], [0.0076183, -0.0020043, -0.0009433], atol=1e-6)


def test_real_px4_v1_14_flight_loads_with_no_flag():
    """A PX4 SITL quadrotor flight (pyulog's sample_px4_events.ulg): actuator_motors [0, 1]; the motors
    above idle for 21.38 s."""
    read = formats.read(real_log("ulog", "sample_px4_events.ulg"))
    assert read.channels["commands"].name.startswith("actuator_motors control[0..3]") and read.command_range == (0, 1)
    assert read.channels["body_rate"].name.startswith("vehicle_angular_velocity")
    np.testing.assert_allclose(np.nanmax(read.channels["commands"].values, axis=0),
                               [0.5490509, 0.5555499, 0.5489363, 0.5535514], atol=1e-6)
    np.testing.assert_allclose(euler_of(read.channels["attitude"]), [0.0013224, -0.0087623, 0.0009020], atol=1e-6)
    flights, _ = streams.to_flights(read, "px4", rate_hz=100)
    assert [len(f) for f in flights] == [2139] and flights[0].t[-1] - flights[0].t[0] == pytest.approx(21.38)


# ---------------------------------------------------------------- logs as they come: cut off, channels missing


@pytest.mark.parametrize("truncate", [0.6, 0.999], ids=["at 60 %", "near the end"])
def test_a_last_message_cut_off_is_a_normal_log(tmp_path, flight, truncate):
    """Logging stops mid-write (disarm, power off): read up to the cut message, with a note, no flag."""
    path = W.write_ulog(flight, tmp_path / "cut.ulg", truncate=truncate)
    read = formats.read(path)
    assert any(re.search(rf"^{re.escape(str(path))}: the last message is cut off \(a \d+-byte message cut off after "
                         r"\d+ bytes; logging stopped mid-write\): read the \d+ bytes before it$", n) for n in read.notes)
    got = resampled(path)
    assert_matches(got, flight, steps_of())
    assert truncate - 0.2 < (got.t[-1] - got.t[0]) / flight.duration_s <= 1


@pytest.mark.parametrize("tail", [b"\x10", b"\x10\x00"], ids=["one byte", "two bytes"])
def test_a_last_header_cut_off_is_a_normal_log(plain, tmp_path, tail):
    path = tmp_path / "cut.ulg"
    path.write_bytes(plain.read_bytes() + tail)
    read = formats.read(path)
    assert any("the last message is cut off (a message header cut off; logging stopped mid-write)" in n
               for n in read.notes)


def test_a_last_message_of_the_wrong_size_is_damage(plain, tmp_path):
    """A data message whose size is not its topic's, running past the end: damage, not a cut-off."""
    path = tmp_path / "bad_tail.ulg"
    path.write_bytes(plain.read_bytes() + struct.pack("<HBH", 999, ord("D"), 0) + bytes(10))
    with pytest.raises(DataError, match=rf"^{re.escape(str(path))}: truncated or corrupted at byte \d+ of \d+ "
                                        r"\(a 999-byte message cut off after 12 bytes\); --skip-bad"):
        formats.read(path)
    assert any("truncated or corrupted" in n for n in formats.read(path, skip_bad=True).notes)


@pytest.mark.parametrize("omit, missing, note", [
    (("actuator_outputs",), ["commands"], "no motor outputs: no topic actuator_motors or actuator_outputs in the log"),
    (("vehicle_local_position",), ["position", "velocity"], "no position: no topic vehicle_local_position in the log"),
    (("vehicle_angular_velocity",), ["body_rate"],
     "no body rates: no topic vehicle_angular_velocity or vehicle_attitude or sensor_combined in the log "
     "(vehicle_attitude: no body_rate fields)"),
    (("vehicle_attitude",), ["attitude"], "no attitude: no topic vehicle_attitude in the log"),
], ids=["no motors", "no position", "no body rates", "no attitude"])
def test_a_channel_with_no_topic_is_left_out_with_a_note(tmp_path, flight, omit, missing, note):
    """A bench log (no motors, no position ...) reads: the channel is left out, a note says what was
    looked for, ``lacks`` names it; making flights of it is a one-line DataError."""
    path = W.write_ulog(flight, tmp_path / "bench.ulg", omit=omit)
    read = formats.read(path)
    assert sorted(set(streams.CHANNELS) - set(read.channels)) == sorted(missing)
    assert f"{path}: {note}" in read.notes, read.notes
    assert formats.lacks(read)[0] == (f"no flight: no stream for {', '.join(missing)} "
                                      "(the notes above say what was looked for)")
    with pytest.raises(DataError) as error:
        streams.to_flights(read, "x", rate_hz=100)
    assert str(error.value).startswith(f"{path}: no stream for {', '.join(missing)}") and "\n" not in str(error.value)


def test_a_topic_with_a_format_and_no_samples_is_said(tmp_path):
    """A topic subscribed but never published: its format is in the file, no data messages."""
    topics = [t for t in W.steady((1.0, 0, 0, 0), (0, 0, 0), (0, 0, 0))]
    topics[-1] = ("actuator_outputs", 0, {"timestamp": np.zeros(0, np.int64)})
    path = tmp_path / "silent.ulg"
    path.write_bytes(W.write_topics(topics))
    read = formats.read(path)
    assert "commands" not in read.channels
    assert f"{path}: no motor outputs: no topic actuator_motors or actuator_outputs in the log " \
           "(actuator_outputs: format only, no samples)" in read.notes


def test_a_map_leaving_a_channel_out_and_a_topic_the_map_names(tmp_path, flight):
    path = W.write_ulog(flight, tmp_path / "bench.ulg", omit=("actuator_outputs",))
    no_commands = dataclasses.replace(ulog.DEFAULT, name="test map",
                                      streams={k: v for k, v in ulog.DEFAULT.streams.items() if k != "commands"})
    assert f"{path}: no motor outputs: the stream map (test map) names no topic for it" in \
        formats.read(path, stream_map=no_commands).notes
    with pytest.raises(DataError, match=r"no topic actuator_outputs for commands \(from the test map\)"):
        formats.read(path, stream_map=with_streams(commands="actuator_outputs"))
