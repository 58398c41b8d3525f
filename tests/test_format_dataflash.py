"""ArduPilot DataFlash logs: a flight written as a .bin (``write_dataflash``) reads back as itself;
NED / FRD become quadtcn's frames with the right signs; every bad file is a one-line DataError."""

import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from logflight import log_flight
from quadtcn import streams
from quadtcn.errors import ConfigError, DataError
from quadtcn.formats import dataflash, detect, read
from quadtcn.formats.streammap import from_dict
from write_dataflash import BOOT_S, FORMATS, JITTER, RATES_HZ, write_bin, write_messages

pytest.importorskip("pymavlink")


def _map(**channels):
    return from_dict({"streams": channels}, "test map", dataflash.DEFAULT)


def _one_flight(path, stream_map=None, **options):
    flights, notes = streams.to_flights(read(path, stream_map=stream_map, **options), "log", rate_hz=100)
    assert len(flights) == 1, notes
    return flights[0], notes


def _tolerance(values: np.ndarray, resolution: float) -> np.ndarray:
    """Per column: twice the largest second difference (linear interpolation errs by at most
    max|x''| h^2 / 8 at each of the writer's and the reader's steps, h <= 1.4 dt at 50 Hz with
    jitter) plus what the file's number format resolves."""
    return 2 * np.abs(np.diff(values, 2, axis=0)).max(axis=0) + resolution


def _assert_matches(read_back, original, angle_resolution=1e-6):
    """``read_back`` (100 Hz, log clock) equals ``original`` interpolated at its times."""
    t = read_back.t - BOOT_S
    edge = (1 + JITTER) / min(RATES_HZ.values())  # the slowest stream's first and last steps
    assert original.t[0] <= t[0] <= original.t[0] + edge and original.t[-1] - edge <= t[-1] <= original.t[-1]
    for name in ("pos", "vel", "body_rate"):
        want = np.stack([np.interp(t, original.t, c) for c in getattr(original, name).T], axis=1)
        error = np.abs(getattr(read_back, name) - want).max(axis=0)
        assert (error <= _tolerance(getattr(original, name), 1e-5)).all(), (name, error)
    euler = np.unwrap(original.euler, axis=0)
    want = Rotation.from_euler("ZYX", np.stack([np.interp(t, original.t, c) for c in euler.T], axis=1)[:, ::-1])
    got = Rotation.from_euler("ZYX", read_back.euler[:, ::-1])
    assert (got.inv() * want).magnitude().max() <= 3 * _tolerance(euler, angle_resolution).max()
    # commands are held: each grid time has the original's command there or one step before
    pwm = np.round(1000 + 1000 * original.u)
    k = np.clip(np.searchsorted(original.t, t + 1e-9) - 1, 0, len(original) - 1)
    same = (read_back.u == pwm[k]).all(axis=1) | (read_back.u == pwm[np.maximum(k - 1, 0)]).all(axis=1)
    assert same.all(), np.flatnonzero(~same)[:5]


@pytest.fixture(scope="module")
def flight():
    return log_flight(seconds=4.0, seed=3)


@pytest.fixture(scope="module")
def full_log(flight, tmp_path_factory):
    """Every message type the reader knows, at their own rates with jitter."""
    return write_bin(flight, tmp_path_factory.mktemp("df") / "full.bin", types=("ATT", "XKF1", "IMU", "RCOU", "XKQ", "RATE"))


@pytest.mark.parametrize("att_centi", [False, True], ids=["4.x float degrees", "3.x centi-degrees"])
def test_round_trip(flight, tmp_path, att_centi):
    path = write_bin(flight, tmp_path / "flight.bin", att_centi=att_centi)
    assert detect(path) == "dataflash"
    read_back, notes = _one_flight(path)
    _assert_matches(read_back, flight, angle_resolution=np.radians(0.01) if att_centi else 1e-6)
    assert any("resampled to 100 Hz" in n for n in notes)


def test_found_lists_every_type_and_instance(full_log):
    found = {name: (count, rate) for name, count, rate in read(full_log).found}
    assert {"ATT", "RCOU", "IMU[0]", "IMU[1]", "XKF1[0]", "XKF1[1]", "XKQ[0]", "RATE", "FMT"} <= set(found)
    assert found["IMU[0]"][0] == found["IMU[1]"][0] and found["IMU[0]"][1] == pytest.approx(400, rel=0.05)
    assert np.isnan(found["FMT"][1])


def test_quaternion_message_and_other_sources(flight, full_log):
    """XKQ's quaternion for attitude, RATE (deg/s) for body rates: the same flight back."""
    read_back, _ = _one_flight(full_log, _map(attitude="XKQ", body_rate="RATE"))
    _assert_matches(read_back, flight)
    core1 = read(full_log, stream_map=_map(attitude="XKQ[1]", position="XKF1[1]"))
    core0 = read(full_log)
    offset = core1.channels["position"].values - core0.channels["position"].values
    assert np.allclose(offset, streams.from_ned_frd(np.full((1, 3), 3.0)), atol=1e-5)  # the writer's core 1: +3 m NED


def test_decoding_agrees_with_pymavlink(full_log):
    from pymavlink import DFReader

    log = DFReader.DFReader_binary(str(full_log))
    first = log.recv_match(type="XKF1", condition="XKF1.C==0")
    got = read(full_log).channels["position"]
    assert got.t[0] == pytest.approx(first.TimeUS * 1e-6)
    assert np.allclose(got.values[0], streams.from_ned_frd(np.array([[first.PN, first.PE, first.PD]]))[0])


def _hover(count: int, rcou: bool = False) -> list:
    """``count`` samples at 100 Hz of known NED values: roll 20 deg (right wing down), pitch 10 deg
    (nose up), yaw 90 deg (nose east); NED position (4, 5, -3) m (3 m up), velocity (1, 2, -0.5) m/s,
    FRD rates (0.1, 0.2, 0.3) rad/s; every output at 1500 us."""
    messages = []
    for k in range(count):
        us = 1_000_000 + 10_000 * k
        messages += [("ATT", (us, 0, 20.0, 0, 10.0, 0, 90.0, 3)),
                     ("XKF1", (us, 0, 0, 0, 0, 1.0, 2.0, -0.5, 0, 4.0, 5.0, -3.0, 0, 0, 0, 0)),
                     ("IMU", (us, 0, 0.1, 0.2, 0.3, 0, 0, -9.81, 0, 0, 40.0, 1, 1, 400, 400))]
        messages += [("RCOU", (us, *([1500] * 14)))] if rcou else []
    return messages


def test_frames_nose_up_pitch_and_yaw_east(tmp_path):
    got = read(write_messages(tmp_path / "known.bin", _hover(3, rcou=True))).channels
    rotation = Rotation.from_quat(got["attitude"].values[0])  # body (x fwd, y left, z up) to world (x N, y W, z up)
    nose, left_wing = rotation.apply([1.0, 0, 0]), rotation.apply([0, 1.0, 0])
    assert np.allclose(nose, [0, -np.cos(np.radians(10)), np.sin(np.radians(10))], atol=1e-6)  # east is -y
    assert left_wing[2] > 0  # right wing down: the left one up
    assert np.allclose(got["position"].values[0], [4.0, -5.0, 3.0], atol=1e-6)
    assert np.allclose(got["velocity"].values[0], [1.0, -2.0, 0.5], atol=1e-6)
    assert np.allclose(got["body_rate"].values[0], [0.1, -0.2, -0.3], atol=1e-6)
    euler = streams.resample(read(tmp_path / "known.bin"), 100)[0][0, 1:4]  # quadtcn's own Euler angles
    assert euler[1] < 0 and euler[2] == pytest.approx(-np.pi / 2)  # nose up is negative pitch about +y (left)


def test_older_ekf2_message_is_used(flight, tmp_path):
    data = write_bin(flight, tmp_path / "ekf3.bin").read_bytes()
    path = tmp_path / "ekf2.bin"
    path.write_bytes(data.replace(b"XKF1", b"NKF1", 1))  # the name lives only in its FMT
    read_back, notes = _one_flight(path)
    assert any("read NKF1" in n for n in notes)
    _assert_matches(read_back, flight)


def test_older_layout_timems_and_chan(tmp_path):
    """ArduCopter 3.1-3.2: TimeMS (ms) and RCOU Chan1..Chan8."""
    formats = dict(FORMATS, RCOU=(34, "IHHHHHHHH", "TimeMS," + ",".join(f"Chan{k}" for k in range(1, 9)), None))
    messages = [("RCOU", (1000 + 10 * k, 1100 + k, 1200, 1300, 1400, 0, 0, 0, 0)) for k in range(3)]
    got = read(write_messages(tmp_path / "old.bin", messages + _hover(3), formats)).channels["commands"]
    assert got.name == "RCOU Chan1 Chan2 Chan3 Chan4"
    assert np.allclose(got.t, [1.0, 1.01, 1.02]) and np.array_equal(got.values[:, 0], [1100, 1101, 1102])


@pytest.mark.parametrize("tail, noted", [(b"\xff" * 300, False), (bytes(range(1, 101)), True)],
                         ids=["erased flash", "block log junk"])
def test_padding_and_junk_after_the_last_message(flight, tmp_path, tail, noted):
    path = write_bin(flight, tmp_path / "padded.bin")
    path.write_bytes(path.read_bytes() + tail)
    read_back, notes = _one_flight(path)
    assert any("junk after the last message" in n for n in notes) == noted
    _assert_matches(read_back, flight)


def _error(path, stream_map=None, **options) -> str:
    with pytest.raises(DataError) as caught:
        streams.to_flights(read(path, stream_map=stream_map, **options), "log", rate_hz=100)
    message = str(caught.value)
    assert "\n" not in message and str(path) in message
    return message


def test_missing_message_lists_those_found(flight, tmp_path):
    message = _error(write_bin(flight, tmp_path / "no_ekf.bin", types=("ATT", "IMU", "RCOU")))
    assert "no XKF1 messages" in message and "ATT, FMT, FMTU, IMU, RCOU" in message


@pytest.mark.parametrize("channels, words", [
    ({"attitude": "GPS"}, "no GPS messages"),
    ({"body_rate": "ATT"}, "ATT has no field GyrX for body_rate"),
    ({"position": "XKF1[2]"}, "XKF1 has no instance 2"),
    ({"attitude": "ATT[1]"}, "ATT has one instance"),
])
def test_bad_map_entries(full_log, channels, words):
    assert words in _error(full_log, _map(**channels))


def test_motor_output_not_logged(full_log):
    bad = from_dict({"commands": {"motors": [0, 1, 2, 15]}}, "test map", dataflash.DEFAULT)
    assert "RCOU has no field C16" in _error(full_log, bad)


def test_map_syntax_and_world_are_config_errors(full_log):
    with pytest.raises(ConfigError, match="not a DataFlash message name"):
        read(full_log, stream_map=_map(position="XKF1[one]"))
    with pytest.raises(ConfigError, match="world must be ned"):
        read(full_log, stream_map=from_dict({"frames": {"world": "enu"}}, "test map", dataflash.DEFAULT))


def test_truncated(flight, tmp_path, capfd):
    path = write_bin(flight, tmp_path / "cut.bin", truncate=7)
    message = _error(path)
    at = int(message.split("at byte ")[1].split()[0])
    assert "truncated or corrupted" in message and path.read_bytes()[at:at + 2] == b"\xa3\x95"
    read_back, notes = _one_flight(path, skip_bad=True)  # everything before the cut message
    assert any("skipped" in n and f"byte {at}" in n for n in notes)
    _assert_matches(read_back, flight)
    assert capfd.readouterr() == ("", "")  # pymavlink's complaints do not get through


def test_corrupted_in_the_middle(flight, tmp_path, capfd):
    data = bytearray(write_bin(flight, tmp_path / "good.bin").read_bytes())
    middle = data.index(b"\xa3\x95", len(data) // 2)  # where a message starts
    garbage = np.random.default_rng(0).integers(0, 0xA3, 40, dtype=np.uint8).tobytes()
    data[middle:middle + 40] = b"\xa3\x95" + bytes([FORMATS["ATT"][0]]) + garbage[3:]  # a false ATT among it
    path = tmp_path / "bad.bin"
    path.write_bytes(bytes(data))
    at = int(_error(path).split("at byte ")[1].split()[0])
    assert at == middle
    good = read(tmp_path / "good.bin")
    skipped = read(path, skip_bad=True)
    assert any("skipped" in n for n in skipped.notes)
    lost = {c: len(good.channels[c].t) - len(s.t) for c, s in skipped.channels.items()}
    assert all(0 <= n <= 2 for n in lost.values()), lost  # 40 bytes hold a message or two
    flights, _ = streams.to_flights(skipped, "log", rate_hz=100)
    assert sum(len(f) for f in flights) >= len(streams.to_flights(good, "log", rate_hz=100)[0][0]) - 2
    assert capfd.readouterr() == ("", "")


def test_clock_running_backwards(flight, tmp_path):
    message = _error(write_bin(flight, tmp_path / "back.bin", backwards="ATT"))
    assert "stream ATT" in message and "clock runs backwards" in message


@pytest.mark.parametrize("content", [b"\xa3\x95", b"\xa3\x95\x80" + bytes(5), b"\xa3\x95\x07" + bytes(600)],
                         ids=["magic only", "cut-off FMT", "undefined type"])
def test_not_a_log(tmp_path, content):
    path = tmp_path / "tiny.bin"
    path.write_bytes(content)
    with pytest.raises(DataError) as caught:
        read(path)
    assert "\n" not in str(caught.value) and str(path) in str(caught.value)


def test_import_loads_no_pymavlink():
    code = "import sys, quadtcn.formats.dataflash; assert 'pymavlink' not in sys.modules"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0
