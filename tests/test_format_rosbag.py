"""ROS bags (ROS 2 sqlite3 and MCAP, ROS 1) through ``formats.read`` and ``streams.to_flights``:
the flight written comes back to interpolation tolerance, and every bad bag is a one-line DataError."""

import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("rosbags")

from logflight import log_flight  # noqa: E402
from write_rosbag import (EPOCH, FLOAT32_ARRAY, MAVROS_CONTROL, PX4_MOTORS, RATES, sample,  # noqa: E402
                          stream_map_toml, write_bag)

from quadtcn.data import formats, streams  # noqa: E402
from quadtcn.errors import DataError  # noqa: E402
from quadtcn.data.formats import rosbag  # noqa: E402

RATE_HZ = 100.0
# storage, commands type, clock, latency (s from stamp to record time)
KINDS = {"sqlite3": ("sqlite3", FLOAT32_ARRAY, "log", 0.005), "mcap": ("mcap", PX4_MOTORS, "log", 0.0),
         "ros1": ("ros1", MAVROS_CONTROL, "header", 0.004)}


@pytest.fixture(scope="module")
def flight():
    return log_flight(seconds=3.0)


def write(flight, tmp_path, kind="sqlite3", *, streams_=None, world="enu", motors=(0, 1, 2, 3), clock=None,
          **options):
    """(what to read, stream-map file) of a bag of ``flight`` of one of ``KINDS``."""
    storage, commands, default_clock, latency = KINDS[kind]
    options = {"commands": commands, "latency": latency, **options}
    bag = write_bag(flight, tmp_path / ("flight.bag" if storage == "ros1" else "flight"), storage=storage,
                    world=world, motors=motors, **options)
    topics = tmp_path / "topics.toml"
    topics.write_text(stream_map_toml(streams_, world=world, clock=clock or default_clock, motors=motors))
    return bag, topics


def flights_of(path, topics, **options):
    found = formats.read(path, stream_map=topics, **options)
    flights, _ = streams.to_flights(found, "bag", rate_hz=RATE_HZ)
    return flights


def assert_matches(got, original, shift_s=0.0, min_fraction=0.9):
    """``got`` (one resampled flight, at least ``min_fraction`` of ``original``'s span) equals
    ``original`` at the same times (log time ``shift_s`` after the stamps) within a tenth of the most
    each quantity changes in one of ``original``'s steps (commands, held, within one step)."""
    t = got.t - EPOCH - shift_s
    assert len(got) >= min_fraction * len(original) * RATE_HZ * original.dt
    truth = sample(original, t)
    pairs = {"euler": (got.euler, _euler(truth["quat"]), original.euler),
             "pos": (got.pos, truth["pos"], original.pos), "vel": (got.vel, truth["vel"], original.vel),
             "body_rate": (got.body_rate, truth["body_rate"], original.body_rate), "u": (got.u, truth["u"], original.u)}
    for name, (value, expected, series) in pairs.items():
        step = np.abs(np.diff(series, axis=0)).max(axis=0)
        error = np.abs(np.angle(np.exp(1j * (value - expected)))) if name == "euler" else np.abs(value - expected)
        assert (error.max(axis=0) <= (1.0 if name == "u" else 0.1) * step).all(), (name, error.max(axis=0), step)


def _euler(quat):
    from quadtcn.data.columns import quaternion_to_euler

    return quaternion_to_euler(quat)


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_round_trip(flight, tmp_path, kind):
    bag, topics = write(flight, tmp_path, kind)
    (got,) = flights_of(bag, topics)
    clock, latency = KINDS[kind][2:]
    assert_matches(got, flight, shift_s=latency if clock == "log" else 0.0)


@pytest.mark.parametrize("kind", ["sqlite3", "mcap"])
def test_bare_storage_file(flight, tmp_path, kind):
    """The .db3 / .mcap file inside the folder reads alone (a recording without metadata.yaml)."""
    bag, topics = write(flight, tmp_path, kind)
    (storage_file,) = bag.glob("*.db3" if kind == "sqlite3" else "*.mcap")
    (got,) = flights_of(storage_file, topics)
    assert_matches(got, flight, shift_s=KINDS[kind][3])


def test_found_lists_every_topic_with_its_rate(flight, tmp_path):
    bag, topics = write(flight, tmp_path, "mcap")
    found = {name.split()[0]: rate for name, _, rate in formats.read(bag, stream_map=topics).found}
    assert set(found) == set(RATES)
    for topic, rate in RATES.items():
        assert found[topic] == pytest.approx(rate, rel=0.05)


def test_odometry_body_twist_is_rotated_to_world(flight, tmp_path):
    from scipy.spatial.transform import Rotation

    bag, topics = write(flight, tmp_path, "mcap")
    # time stamps near 1.7e9 s carry 0.2 us: a velocity changing by a few m/s^2 is exact to 1e-5
    for velocity_topic in ("/odom", "/twist"):  # body twist rotated; TwistStamped already in world
        topics.write_text(stream_map_toml({"velocity": velocity_topic}, clock="log"))
        velocity = formats.read(bag, stream_map=topics).channels["velocity"]
        truth = sample(flight, velocity.t - EPOCH)
        np.testing.assert_allclose(velocity.values, truth["vel"], atol=1e-5)
    # the bag's twist is in the body frame, far from the world velocity: a reader that took it as
    # it is would fail the check above
    body = Rotation.from_quat(truth["quat"]).inv().apply(truth["vel"])
    assert np.abs(body - truth["vel"]).max() > 0.5 * np.abs(truth["vel"]).max()


def test_ned_map(flight, tmp_path):
    bag, topics = write(flight, tmp_path, "sqlite3", world="ned")
    (got,) = flights_of(bag, topics)
    assert_matches(got, flight, shift_s=KINDS["sqlite3"][3])


def test_motors_pick_the_outputs(flight, tmp_path):
    bag, topics = write(flight, tmp_path, "mcap", motors=(5, 2, 11, 0))
    (got,) = flights_of(bag, topics)
    assert_matches(got, flight)


def test_tf_frame(flight, tmp_path):
    bag, topics = write(flight, tmp_path, "mcap", streams_={"attitude": "/tf:base_link", "position": "/tf:base_link"})
    (got,) = flights_of(bag, topics)
    assert_matches(got, flight)
    topics.write_text(stream_map_toml({"position": "/tf"}, clock="log"))
    one_line_error(bag, topics, 'name the frame in the stream map, e.g. position = "/tf:base_link"')
    topics.write_text(stream_map_toml({"position": "/tf:nothing"}, clock="log"))
    one_line_error(bag, topics, "no transform to nothing \\(child frames: base_link, camera\\)")


def test_truncated_bag_with_skip_bad_reads_what_comes_before(flight, tmp_path):
    for kind in ("sqlite3", "mcap"):
        bag, topics = write(flight, tmp_path / kind, kind, truncate=0.6)
        found = formats.read(bag, stream_map=topics, skip_bad=True)
        assert any("cut short" in note for note in found.notes)
        (got,) = streams.to_flights(found, "bag", rate_hz=RATE_HZ)[0]
        assert_matches(got, flight, shift_s=KINDS[kind][3], min_fraction=0.3)
        assert got.duration_s < 0.8 * flight.duration_s


def one_line_error(path, topics, match, **options):
    with pytest.raises(DataError, match=match) as error:
        flights_of(path, topics, **options)
    assert "\n" not in str(error.value) and str(path) in str(error.value)
    return str(error.value)


@pytest.mark.parametrize("kind", ["sqlite3", "mcap", "ros1"])
def test_truncated_bag_is_one_line(flight, tmp_path, kind):
    bag, topics = write(flight, tmp_path, kind, truncate=0.6)
    one_line_error(bag, topics, "cannot open the bag .*: it is cut short, damaged")
    if kind == "ros1":  # no index, nothing to read: reindex first
        one_line_error(bag, topics, "reindex", skip_bad=True)


def test_no_stream_map_says_how_to_write_one(flight, tmp_path):
    bag, topics = write(flight, tmp_path, "sqlite3")
    with pytest.raises(DataError, match="--topics FILE") as error:
        formats.read(bag)
    assert "\n" not in str(error.value)
    assert rosbag.DEFAULT.streams == {}
    topics.write_text(stream_map_toml().replace('commands = "/motors"\n', ""))
    one_line_error(bag, topics, "no topic for commands.*--topics FILE")


def test_topic_not_in_bag_lists_the_topics(flight, tmp_path):
    bag, topics = write(flight, tmp_path, "sqlite3", omit=("/imu",))
    message = one_line_error(bag, topics, "topic /imu .*not in the bag")
    assert "/mocap/pose (geometry_msgs/msg/PoseStamped)" in message


def test_type_that_cannot_give_the_channel(flight, tmp_path):
    bag, topics = write(flight, tmp_path, "sqlite3", streams_={"position": "/imu"})
    one_line_error(bag, topics, "sensor_msgs/Imu, which gives no position")


def test_motors_beyond_the_outputs(flight, tmp_path):
    bag, topics = write(flight, tmp_path, "ros1")
    topics.write_text(stream_map_toml(clock="header", motors=(0, 1, 2, 8)))
    one_line_error(bag, topics, "8 outputs.*names output 8")


def test_header_clock_needs_a_header(flight, tmp_path):
    bag, topics = write(flight, tmp_path, "sqlite3", clock="header")
    one_line_error(bag, topics, 'no header stamp; set \\[time\\] clock = "log"')


def test_sqlite_bag_without_definitions_names_the_type(flight, tmp_path):
    bag, topics = write(flight, tmp_path, "sqlite3", commands=PX4_MOTORS, definitions=False)
    one_line_error(bag, topics, "cannot decode px4_msgs/msg/ActuatorMotors")


def test_clock_running_backwards(flight, tmp_path):
    bag, topics = write(flight, tmp_path, "ros1", backwards="/imu")
    one_line_error(bag, topics, "clock runs backwards")


def test_import_quadtcn_leaves_rosbags_unloaded():
    code = "import sys, quadtcn, quadtcn.data.formats.rosbag; assert not [m for m in sys.modules if m.startswith('rosbags')]"
    subprocess.run([sys.executable, "-c", code], check=True)
