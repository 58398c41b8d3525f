"""ArduPilot DataFlash logs that real firmware wrote (tests/data/dataflash/SOURCE.md): they load
with no flag, and known values read from them come back: a sample's attitude against the raw
values, the motors' range, the flight's duration; the EKF's quaternion agrees with ATT."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import real_log
from quadtcn.data import streams
from quadtcn.data.formats import dataflash, lacks, read
from quadtcn.data.formats.streammap import from_dict

pytest.importorskip("pymavlink")


def _map(**channels):
    return from_dict({"streams": channels}, "test map", dataflash.DEFAULT)


def _roll_pitch_yaw(stream, k: int = 0) -> np.ndarray:
    """[3] deg: sample k's NED roll, pitch, yaw (0..360), as ArduPilot logs them (quadtcn's pitch
    and yaw change sign)."""
    roll, pitch, yaw = np.degrees(Rotation.from_quat(stream.values[k]).as_euler("ZYX")[::-1])
    return np.array([roll, -pitch, np.mod(-yaw, 360.0)])


def test_real_log_cut_off_mid_record_loads_with_no_flag():
    """pymavlink's tests/test.BIN: ArduPlane V3.8.2 (EKF2 NKF1, IMU + IMU2), exactly 64 KiB, its last
    record cut off after 24 bytes. Known values from its first ATT and NKF1 messages."""
    got = read(real_log("dataflash", "test.BIN"))
    assert any("last message is cut off after 24 bytes" in n and "read the 65512 bytes" in n for n in got.notes)
    assert any("read NKF1 (EKF2) for XKF1" in n for n in got.notes)
    channels = got.channels
    attitude = Rotation.from_quat(channels["attitude"].values[0]).as_euler("ZYX")[::-1]
    # ATT Roll -7.18, Pitch 2.58, Yaw 337.1 deg (NED): quadtcn's pitch and yaw change sign
    assert np.allclose(np.degrees(attitude), [-7.18, -2.58, 360 - 337.1], atol=1e-3)
    assert channels["attitude"].t[0] == pytest.approx(81.795644)
    assert channels["attitude"].t[-1] - channels["attitude"].t[0] == pytest.approx(0.97469, abs=1e-5)
    assert np.allclose(channels["position"].values[0], [0.9315431, 5.7226481, -1.2151876], atol=1e-6)
    assert channels["commands"].name == "RCOU C1 C2 C3 C4" and got.command_range == (1000.0, 2000.0)
    assert channels["commands"].values.min() == 1100 and channels["commands"].values.max() == 1560
    flights, _ = streams.to_flights(got, "plane", rate_hz=50)
    assert sum(len(f) for f in flights) == 44  # split once, by the IMU's 55 ms gap


def test_real_log_ekf_quaternion_agrees_with_att():
    """test.BIN's EKF2 quaternion (NKQ1, the board's) with its AHRS_TRIM_X 0.048 rad (2.8 deg) taken
    out says ATT's attitude to 0.05 deg at every NKQ1 sample (ATT logged within 0.3 ms of each)."""
    path = real_log("dataflash", "test.BIN")
    att = read(path).channels["attitude"]
    got = read(path, stream_map=_map(attitude="XKQ"))
    nkq = got.channels["attitude"]
    assert nkq.name == "NKQ1 Q1 Q2 Q3 Q4" and any("AHRS_TRIM_X 0.04818" in n for n in got.notes)
    nearest = np.abs(att.t[:, None] - nkq.t[None, :]).argmin(axis=0)
    assert np.abs(att.t[nearest] - nkq.t).max() < 3e-4
    angle = (Rotation.from_quat(att.values[nearest]).inv() * Rotation.from_quat(nkq.values)).magnitude()
    assert np.degrees(angle).max() < 0.05


def test_real_copter_4_6_bench_log():
    """ArduCopter V4.6.2 on a Pixhawk4 (QUAD/X), 0.4 s disarmed: the 4.x layout (XKF1, IMU, XKQ with
    instance columns), range from MOT_PWM_MIN / MAX, a cut-off last record; no flight, said by lacks."""
    path = real_log("dataflash", "backend_log_80k.bin")
    got = read(path)
    assert any("the last message is cut off after 2 bytes" in n for n in got.notes)
    assert [got.channels[c].name for c in streams.CHANNELS] == [
        "ATT Roll Pitch Yaw", "XKF1[0] PN PE PD", "XKF1[0] VN VE VD", "IMU[0] GyrX GyrY GyrZ", "RCOU C1 C2 C3 C4"]
    attitude = got.channels["attitude"]  # first ATT: TimeUS 140186526, Roll -3.914, Pitch 3.525, Yaw 99.179
    assert attitude.t[0] == pytest.approx(140.186526)
    assert np.allclose(_roll_pitch_yaw(attitude), [-3.9143732, 3.5254173, 99.1792068], atol=1e-5)
    assert np.allclose(got.channels["position"].values[0], [0.0748086, -0.1777133, -0.3028075], atol=1e-6)
    assert got.command_range == (1120.0, 1920.0) and (got.channels["commands"].values == 1120).all()
    assert lacks(got) == ["no flight: motors never above idle (every command <= 1120 at all 4 samples)"]
    for source in ("XKQ", "AHR2"):  # the EKF's and the backup AHRS's quaternions: the same attitude
        other = read(path, stream_map=_map(attitude=source)).channels["attitude"]
        assert np.allclose(_roll_pitch_yaw(other), [-3.91, 3.52, 99.18], atol=0.2), source


def test_real_copter_3_3_flight_loads_with_no_flag():
    """ArduCopter V3.3-dev on a Pixhawk (PX4v2, QUAD), the first 2,000,000 bytes of a 242 s log:
    TimeMS, EKF1, RCOU Ch1..Ch4, range RC3_MIN / MAX, cut mid-record; one flight of 98.8 s."""
    got = read(real_log("dataflash", "log171_2MB.bin"))
    assert any("cut off after 14 bytes" in n and "read the 1999986 bytes" in n for n in got.notes)
    assert [got.channels[c].name for c in streams.CHANNELS] == [
        "ATT Roll Pitch Yaw", "EKF1 PN PE PD", "EKF1 VN VE VD", "IMU GyrX GyrY GyrZ", "RCOU Ch1 Ch2 Ch3 Ch4"]
    attitude = got.channels["attitude"]  # ATT 1 and 1000: TimeMS 11478 and 114510
    assert attitude.t[0] == pytest.approx(11.478) and attitude.t[999] == pytest.approx(114.51)
    assert np.allclose(_roll_pitch_yaw(attitude, 0), [-0.38, -0.27, 359.05], atol=1e-6)
    assert np.allclose(_roll_pitch_yaw(attitude, 999), [1.06, 13.52, 348.41], atol=1e-6)
    commands = got.channels["commands"]
    assert got.command_range == (1000.0, 1900.0) and commands.values.min() == 1000
    assert np.array_equal(commands.values.max(axis=0), [1792, 1784, 1724, 1747])
    assert lacks(got)[0] == "flight: every channel found; motors above idle over 98.91 s"
    flights, _ = streams.to_flights(got, "log", rate_hz=50)
    assert len(flights) == 1 and (flights[0].t[0], flights[0].t[-1]) == pytest.approx((74.698, 173.518))
