"""ArduPilot DataFlash logs: a flight written as a .bin (``write_dataflash``) reads back as itself;
NED / FRD become quadtcn's frames with the right signs; every bad file is a one-line DataError."""

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from logflight import log_flight
from quadtcn.data import streams
from quadtcn.errors import ConfigError, DataError
from quadtcn.data.formats import dataflash, detect, lacks, read
from quadtcn.data.formats.streammap import from_dict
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


@pytest.mark.parametrize("types, missing, note", [
    (("ATT", "XKF1", "IMU"), ["commands"], "no motor outputs: no RCOU messages in the log"),
    (("ATT", "IMU", "RCOU"), ["position", "velocity"],
     "no position: no XKF1 or NKF1 messages in the log (nor EKF1, as ArduCopter 3.2-3.3 logs it)"),
    (("ATT", "XKF1", "RCOU"), ["body_rate"], "no body rates: no IMU or RATE messages in the log"),
], ids=["no motors", "no position", "no body rates"])
def test_a_channel_with_no_message_is_left_out_with_a_note(flight, tmp_path, types, missing, note):
    """A bench log reads: the channel is left out, a note says what was looked for, ``lacks`` names it;
    making flights of it is a one-line DataError."""
    path = write_bin(flight, tmp_path / "bench.bin", types=types)
    got = read(path)
    assert sorted(set(streams.CHANNELS) - set(got.channels)) == sorted(missing)
    assert f"{path}: {note}" in got.notes, got.notes
    assert lacks(got)[0] == (f"no flight: no stream for {', '.join(missing)} "
                            "(the notes above say what was looked for)")
    assert f"no stream for {', '.join(missing)}" in _error(path)


def test_a_message_the_map_names_must_be_there(flight, tmp_path):
    path = write_bin(flight, tmp_path / "no_ekf.bin", types=("ATT", "IMU", "RCOU"))
    message = _error(path, _map(position="XKF1[1]"))
    assert "no XKF1 messages" in message and "ATT, FMT, FMTU, IMU, RCOU" in message
    kept = {k: v for k, v in dataflash.DEFAULT.streams.items() if k != "commands"}
    no_commands = dataclasses.replace(dataflash.DEFAULT, name="test map", streams=kept)
    assert f"{path}: no motor outputs: the stream map (test map) names no message for it" in \
        read(path, stream_map=no_commands).notes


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


@pytest.mark.parametrize("cut", [7, 60, 1], ids=["inside a message", "inside a header", "one byte"])
def test_a_last_message_cut_off_is_a_normal_log(flight, tmp_path, capfd, cut):
    """Logging stops mid-write at disarm or power-off: read up to the cut message, with a note, no flag."""
    whole = write_bin(flight, tmp_path / "whole.bin")
    data = whole.read_bytes()
    last = data.rindex(b"\xa3\x95")
    keep = {7: len(data) - 7, 60: last + 2, 1: last + 1}[cut]
    path = tmp_path / "cut.bin"
    path.write_bytes(data[:keep])
    read_back, notes = _one_flight(path)
    assert any(f"the last message is cut off after {keep - last} bytes" in n and f"read the {last} bytes" in n
               for n in notes), notes
    _assert_matches(read_back, flight)
    def count(log):
        return sum(n for _, n, _ in read(log).found)
    assert count(whole) - count(path) == 1  # only the cut message is lost
    assert capfd.readouterr() == ("", "")  # pymavlink's complaints do not get through


def test_damage_before_the_end_still_needs_skip_bad(flight, tmp_path, capfd):
    """A message cut off with whole messages after it is damage: one line, or --skip-bad."""
    data = write_bin(flight, tmp_path / "whole.bin").read_bytes()
    middle = data.index(b"\xa3\x95", len(data) // 2)
    path = tmp_path / "hole.bin"
    path.write_bytes(data[:middle + 10] + data[middle + 30:])  # 20 bytes gone from one message
    message = _error(path)
    at = int(message.split("at byte ")[1].split()[0])
    assert "truncated or corrupted" in message and "--skip-bad" in message and at == middle
    read_back, notes = _one_flight(path, skip_bad=True)
    assert any("skipped" in n and f"byte {at}" in n for n in notes)
    assert capfd.readouterr() == ("", "")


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
    code = "import sys, quadtcn.data.formats.dataflash; assert 'pymavlink' not in sys.modules"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0


# ---------------------------------------------------------------- firmware versions


def _parm(name: str, value: float):
    return ("PARM", (0, name, value))


def test_ardupilot_3_x_names_and_parameters(tmp_path):
    """3.4-3.6 layouts: EKF2 per-core NKF1 / NKF6, IMU2 for the second IMU; both EKFs logged with
    AHRS_EKF_TYPE 2; motors on other outputs (SERVOn_FUNCTION 33..36) and MOT_PWM_MIN / MAX."""
    formats = dict(FORMATS, PARM=(64, "QNf", "TimeUS,Name,Value", None))
    for old, new, mtype in (("NKF1", "XKF1", 72), ("NKF6", "XKF1", 73), ("IMU2", "IMU", 92)):
        _, fmt, columns, _ = FORMATS[new]
        drop = columns.split(",").index("C" if new == "XKF1" else "I")  # no instance column then
        formats[old] = (mtype, fmt[:drop] + fmt[drop + 1:], ",".join(c for i, c in enumerate(columns.split(",")) if i != drop), None)
    functions = {1: 35, 2: 33, 3: 36, 4: 34, 5: 0}
    messages = [_parm(f"SERVO{k}_FUNCTION", v) for k, v in functions.items()]
    messages += [_parm("AHRS_EKF_TYPE", 2), _parm("MOT_PWM_MIN", 1100), _parm("MOT_PWM_MAX", 1900)]
    for name, values in _hover(3, rcou=True):
        messages.append((name, values))
        if name == "XKF1":
            nkf = values[:1] + values[2:]
            messages += [("NKF1", nkf), ("NKF6", nkf[:8] + (nkf[8] + 1.0,) + nkf[9:])]
            messages.append(("XKF1", values[:9] + (values[9] + 50.0,) + values[10:]))  # EKF3: not the active one
        if name == "IMU":
            messages.append(("IMU2", values[:1] + values[2:]))
    got = read(write_messages(tmp_path / "old.bin", messages, formats))
    assert got.channels["position"].name == "NKF1 PN PE PD"
    assert np.allclose(got.channels["position"].values[0], [4.0, -5.0, 3.0])
    assert any("AHRS_EKF_TYPE 2; read NKF1 (EKF2) for XKF1" in n for n in got.notes), got.notes
    assert any("motors 1-4 on RCOU C2, C4, C1, C3" in n for n in got.notes)
    assert got.channels["commands"].name == "RCOU C2 C4 C1 C3" and got.command_range == (1100.0, 1900.0)
    core1 = read(tmp_path / "old.bin", stream_map=_map(position="XKF1[1]", body_rate="IMU[1]"))
    assert core1.channels["position"].name == "NKF6 PN PE PD" and core1.channels["position"].values[0][0] == 5.0
    assert core1.channels["body_rate"].name == "IMU2 GyrX GyrY GyrZ"


def test_ardupilot_3_3_names_and_throttle_range(tmp_path):
    """3.3: TimeMS, the first EKF's EKF1 for position and velocity, RCOU Ch1..Ch4, PARM without a
    time; no MOT_PWM_MIN, so the motors' range is RC3_MIN / RC3_MAX (a copter: MOT_* parameters)."""
    formats = dict(FORMATS, PARM=(64, "Nf", "Name,Value", None),
                   EKF1=(72, "IccCffffffccc", "TimeMS,Roll,Pitch,Yaw,VN,VE,VD,PN,PE,PD,GX,GY,GZ", None),
                   RCOU=(34, "Ihhhh", "TimeMS,Ch1,Ch2,Ch3,Ch4", None))
    messages = [("PARM", parm) for parm in (("MOT_SPIN_ARMED", 50), ("RC3_MIN", 1000), ("RC3_MAX", 1900))]
    for k in range(3):
        messages += [("EKF1", (1000 + 10 * k, 0, 0, 0, 1.0, 2.0, -0.5, 4.0, 5.0, -3.0 - k, 0, 0, 0)),
                     ("RCOU", (1000 + 10 * k, 1100, 1200, 1300, 1400 + k))]
    hover = [m for m in _hover(3) if m[0] != "XKF1"]
    got = read(write_messages(tmp_path / "ac33.bin", messages + hover, formats))
    position = got.channels["position"]
    assert position.name == "EKF1 PN PE PD" and np.allclose(position.t, [1.0, 1.01, 1.02])
    assert np.allclose(position.values[:, 2], [3.0, 4.0, 5.0])  # PD -3, -4, -5 m: up
    assert np.allclose(got.channels["velocity"].values[0], [1.0, -2.0, 0.5])
    assert any("no XKF1; read EKF1 (AP_NavEKF) for XKF1" in n for n in got.notes), got.notes
    assert got.channels["commands"].name == "RCOU Ch1 Ch2 Ch3 Ch4" and got.command_range == (1000.0, 1900.0)
    assert np.array_equal(got.channels["commands"].values[:, 3], [1400, 1401, 1402])
    assert any("motor range [1000, 1900] from RC3_MIN, RC3_MAX" in n for n in got.notes)


# ---------------------------------------------------------------- each channel's best source present

# formats the writer does not define: AHR2 4.x (with its quaternion) and 3.x (angles only), EKF2's
# quaternion of core 0 in 3.6's per-core layout
SOURCE_FORMATS = dict(FORMATS, AHR2=(63, "QccCfLLffff", "TimeUS,Roll,Pitch,Yaw,Alt,Lat,Lng,Q1,Q2,Q3,Q4", None),
                      NKQ1=(184, "Qffff", "TimeUS,Q1,Q2,Q3,Q4", None))
AHR2_3X = (63, "QccCfLL", "TimeUS,Roll,Pitch,Yaw,Alt,Lat,Lng", None)
# each source of attitude says another yaw (deg, NED), so the one read shows which was taken
YAW = {"ATT": 90.0, "XKQ": 80.0, "NKQ1": 75.0, "AHR2": 70.0}


def _wxyz(yaw_deg: float) -> tuple:
    """FRD-to-NED quaternion, scalar first, of roll 20 deg, pitch 10 deg and ``yaw_deg``."""
    x, y, z, w = Rotation.from_euler("ZYX", [yaw_deg, 10.0, 20.0], degrees=True).as_quat()
    return w, x, y, z


def _attitude_log(path, types, formats=SOURCE_FORMATS):
    """Three samples at 100 Hz of the given attitude messages (each with its own ``YAW``) beside
    XKF1, IMU and RCOU."""
    messages = [m for m in _hover(3, rcou=True) if m[0] != "ATT"]
    for k in range(3):
        us = 1_000_000 + 10_000 * k
        quaternion = _wxyz(YAW["AHR2"]) if formats is SOURCE_FORMATS else ()  # 3.x: angles only
        rows = {"ATT": (us, 0, 20.0, 0, 10.0, 0, YAW["ATT"], 3), "XKQ": (us, 0, *_wxyz(YAW["XKQ"])),
                "NKQ1": (us, *_wxyz(YAW["NKQ1"])), "AHR2": (us, 20.0, 10.0, YAW["AHR2"], 0, 0, 0, *quaternion)}
        messages += [(name, rows[name]) for name in types]
    return read(write_messages(path, messages, formats))


def _roll_pitch_yaw(stream, k: int = 0) -> np.ndarray:
    """[3] deg: sample k's NED roll, pitch, yaw (0..360), as ArduPilot logs them (quadtcn's pitch
    and yaw change sign)."""
    roll, pitch, yaw = np.degrees(Rotation.from_quat(stream.values[k]).as_euler("ZYX")[::-1])
    return np.array([roll, -pitch, np.mod(-yaw, 360.0)])


@pytest.mark.parametrize("types, taken, name, notes", [
    (("ATT", "XKQ", "AHR2"), "ATT", "ATT Roll Pitch Yaw", []),
    (("XKQ", "AHR2"), "XKQ", "XKQ[0] Q1 Q2 Q3 Q4", ["no ATT messages: attitude from XKQ"]),
    (("NKQ1", "AHR2"), "NKQ1", "NKQ1 Q1 Q2 Q3 Q4",
     ["no ATT messages: attitude from XKQ", "no XKQ; read NKQ1 (EKF2) for XKQ"]),
    (("AHR2",), "AHR2", "AHR2 Q1 Q2 Q3 Q4", ["no ATT messages: attitude from AHR2"]),
], ids=["ATT first", "then XKQ", "EKF2 per core", "AHR2 last"])
def test_attitude_from_the_best_source_present(tmp_path, types, taken, name, notes):
    """ATT, else the EKF's quaternion (XKQ, NKQ, XKQ1, NKQ1), else AHR2: the one read is named, its
    values come back, a note says why where it is not ATT."""
    got = _attitude_log(tmp_path / "att.bin", types)
    assert got.channels["attitude"].name == name
    assert np.allclose(_roll_pitch_yaw(got.channels["attitude"]), [20.0, 10.0, YAW[taken]], atol=1e-4)
    assert [n for n in got.notes if "attitude" in n or "XKQ" in n] == [f"{got.source}: {n}" for n in notes]


def test_the_ekfs_quaternion_has_the_level_trim_taken_out(tmp_path):
    """XKQ is the board's attitude; the vehicle's (ATT's) is it turned back by AHRS_TRIM_X / Y (rad),
    as AP_AHRS does: q_board = q_vehicle * q_trim, written here with scipy."""
    trim = Rotation.from_euler("ZYX", [0.0, -0.03, 0.05])  # roll trim 0.05, pitch trim -0.03 rad
    vehicle = Rotation.from_euler("ZYX", [80.0, 10.0, 20.0], degrees=True)
    x, y, z, w = (vehicle * trim).as_quat()
    messages = [("XKQ", (1_000_000 + 10_000 * k, 0, w, x, y, z)) for k in range(3)]
    messages += [("PARM", (0, "AHRS_TRIM_X", 0.05)), ("PARM", (0, "AHRS_TRIM_Y", -0.03))]
    formats = dict(FORMATS, PARM=(64, "QNf", "TimeUS,Name,Value", None))
    got = read(write_messages(tmp_path / "trim.bin", messages + _hover(3), formats), stream_map=_map(attitude="XKQ"))
    assert np.allclose(_roll_pitch_yaw(got.channels["attitude"]), [20.0, 10.0, 80.0], atol=1e-4)
    assert f"{got.source}: XKQ[0] is the board's attitude: AHRS_TRIM_X 0.05, AHRS_TRIM_Y -0.03 rad taken out, " \
        "as ATT has them" in got.notes


def test_attitude_from_ahr2_angles_in_3_x(tmp_path):
    """3.x's AHR2 has no quaternion: its Roll Pitch Yaw (centi-degrees in the file) are read."""
    got = _attitude_log(tmp_path / "ahr2.bin", ("AHR2",), dict(SOURCE_FORMATS, AHR2=AHR2_3X))
    assert got.channels["attitude"].name == "AHR2 Roll Pitch Yaw"
    assert np.allclose(_roll_pitch_yaw(got.channels["attitude"]), [20.0, 10.0, YAW["AHR2"]], atol=1e-4)


def _rates_log(path, imu_hz: float | None, rate_hz: float | None):
    """One second of the hover's messages but body rates: IMU (0.1, 0.2, 0.3 rad/s FRD) and RATE
    (10, 20, 30 deg/s FRD), each at its rate or left out (None)."""
    messages = [m for m in _hover(3, rcou=True) if m[0] != "IMU"]
    for hz, name, values in ((imu_hz, "IMU", (0, 0.1, 0.2, 0.3, 0, 0, -9.81, 0, 0, 40.0, 1, 1, 400, 400)),
                             (rate_hz, "RATE", (0, 10.0, 0, 0, 20.0, 0, 0, 30.0, 0, 0, 0, 0))):
        messages += [(name, (1_000_000 + round(1e6 * k / hz), *values)) for k in range(int(hz or 0))]
    return read(write_messages(path, messages))


@pytest.mark.parametrize("imu_hz, rate_hz, name, rads, note", [
    (25.0, 10.0, "IMU[0] GyrX GyrY GyrZ", (0.1, 0.2, 0.3), None),
    (None, 10.0, "RATE R P Y", np.radians([10.0, 20.0, 30.0]), "no IMU messages: body_rate from RATE"),
    (25.0, 400.0, "IMU[0] GyrX GyrY GyrZ", (0.1, 0.2, 0.3),
     'body_rate from IMU at 25 Hz; RATE is logged at 400 Hz ([streams] body_rate = "RATE" in a stream map reads it)'),
], ids=["IMU first", "RATE without IMU", "a faster RATE is noted"])
def test_body_rates_from_the_best_source_present(tmp_path, imu_hz, rate_hz, name, rads, note):
    """IMU (rad/s), else RATE (deg/s): the one read is named, its values come back in FLU rad/s; a
    note says why where it is RATE, and says where RATE is logged far faster (ATTITUDE_FAST)."""
    got = _rates_log(tmp_path / "rates.bin", imu_hz, rate_hz)
    stream = got.channels["body_rate"]
    assert stream.name == name and stream.rate_hz == pytest.approx(imu_hz or rate_hz)
    assert np.allclose(stream.values, np.array(rads) * [1, -1, -1], atol=1e-6)  # FRD -> FLU
    assert [n for n in got.notes if "body_rate" in n] == ([] if note is None else [f"{got.source}: {note}"])


def test_a_map_naming_a_later_source_reads_it(tmp_path):
    """A stream map overrides the order: body_rate = "RATE" reads RATE though IMU is there."""
    path = _rates_log(tmp_path / "rates.bin", 25.0, 400.0).source
    got = read(path, stream_map=_map(body_rate="RATE", attitude="XKF1"))
    assert got.channels["body_rate"].name == "RATE R P Y" and got.channels["attitude"].name == "XKF1[0] Roll Pitch Yaw"
    assert not any("body_rate" in n for n in got.notes)
