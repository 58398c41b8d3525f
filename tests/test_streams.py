"""streams: timestamped streams to uniform flights (slerp, held commands, gaps), and the CSV path
through it (``--rate``, jittering clocks)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from logflight import log_flight
from quadtcn.data import readers, streams, windowing
from quadtcn.errors import DataError
from quadtcn.data.flight import COLUMNS
from quadtcn.data.streams import Stream, Streams


def _streams(flight, rates=None, jitter=0.0, seed=0, **overrides) -> Streams:
    """The channels of ``flight`` sampled at their own ``rates`` (Hz) from its exact samples' interpolants."""
    rng = np.random.default_rng(seed)
    rates = {"attitude": 250.0, "position": 50.0, "velocity": 100.0, "body_rate": 400.0, "commands": 100.0, **(rates or {})}
    source = {"attitude": streams.quaternion_from_euler(flight.euler), "position": flight.pos, "velocity": flight.vel,
              "body_rate": flight.body_rate, "commands": flight.u}
    channels = {}
    for channel, rate in rates.items():
        t = np.arange(flight.t[0], flight.t[-1], 1.0 / rate)
        t = t + jitter / rate * rng.uniform(-1, 1, t.shape) * (np.arange(t.size) > 0)
        if channel == "attitude":
            from scipy.spatial.transform import Slerp
            values = Slerp(flight.t, Rotation.from_quat(source[channel]))(t).as_quat()
        elif channel == "commands":
            values = source[channel][np.searchsorted(flight.t, t + 1e-9, side="right") - 1]
        else:
            values = np.stack([np.interp(t, flight.t, column) for column in source[channel].T], 1)
        channels[channel] = Stream(channel, t, values)
    channels.update(overrides)
    return Streams("log.bin", channels, command_range=(0.0, 1.0), trim_idle=False)


def test_slerp_follows_a_known_rotation_between_sparse_samples():
    # a constant-rate rotation about a tilted axis, sampled at 10 Hz: slerp is exact on it
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    rate_rad_s = 2.0

    def attitude(t):
        return Rotation.from_rotvec(np.outer(t, axis) * rate_rad_s)

    sparse = np.arange(0.0, 2.0, 0.1)
    fine = np.arange(0.0, 1.9, 0.01)
    others = {c: Stream(c, fine, np.zeros((fine.size, 3))) for c in ("position", "velocity", "body_rate")}
    log = Streams("known.log", {"attitude": Stream("q", sparse, attitude(sparse).as_quat()), **others,
                                "commands": Stream("u", fine, np.full((fine.size, 4), 0.5))}, (0.0, 1.0), False)
    table, _ = streams.resample(log, 100.0)
    got = Rotation.from_euler("ZYX", table[:, 3:0:-1])
    error = (got.inv() * attitude(table[:, 0])).magnitude()
    assert error.max() < 1e-9
    # per-component interpolation of the quaternion would not be: the check can fail
    linear = np.stack([np.interp(table[:, 0], sparse, c) for c in attitude(sparse).as_quat().T], 1)
    assert (Rotation.from_quat(linear).inv() * attitude(table[:, 0])).magnitude().max() > 1e3 * max(error.max(), 1e-12)


def test_multi_rate_streams_resample_to_the_flight():
    flight = log_flight(seconds=3.0)
    flights, notes = streams.to_flights(_streams(flight, jitter=0.2), "log", rate_hz=100.0)
    (got,) = flights
    assert abs(got.dt - 0.01) < 1e-9 and any("resampled to 100 Hz (given)" in n for n in notes)
    start = int(round((got.t[0] - flight.t[0]) / flight.dt))
    want = flight.table()[start:start + len(got)]
    # 50 Hz position and jittered clocks: interpolation error only (smooth signals, 1-2 Hz)
    assert np.abs(got.pos - want[:, 4:7]).max() < 5e-3
    assert np.abs(got.euler - want[:, 1:4]).max() < 5e-3
    assert np.abs(got.u - want[:, 13:17]).max() < 0.05


def test_default_rate_is_the_commands_and_slower_streams_are_named():
    flight = log_flight(seconds=2.0)
    rate, why = streams.choose_rate(_streams(flight, rates={"commands": 200.3}))
    assert rate == 200.0 and "motor commands" in why
    _, notes = streams.resample(_streams(flight))
    assert any("upsampled to 100 Hz (commands held, the rest interpolated): position 50 Hz" in n for n in notes)


def test_commands_are_held_not_interpolated():
    flight = log_flight(seconds=2.0)
    log = _streams(flight, rates={"commands": 20.0, "position": 200.0})
    table, _ = streams.resample(log, 100.0)
    commands = log.channels["commands"]
    slack = streams.HOLD_SLACK * np.median(np.diff(commands.t))
    held = commands.values[np.searchsorted(commands.t, table[:, 0] + slack, side="right") - 1]
    assert len(np.unique(held, axis=0)) < len(held) / 4  # each 20 Hz command over about 5 rows
    np.testing.assert_array_equal(table[:, 13:17], held)


def test_a_gap_in_any_stream_splits_the_flight():
    flight = log_flight(seconds=4.0)
    log = _streams(flight)
    body = log.channels["body_rate"]
    cut = (body.t > 1.5) & (body.t < 1.8)
    log = _streams(flight, body_rate=Stream("gyro", body.t[~cut], body.values[~cut]))
    flights, notes = streams.to_flights(log, "log", rate_hz=100.0)
    assert len(flights) == 2 and [f.name for f in flights] == ["log_seg1", "log_seg2"]
    assert flights[0].t[-1] < 1.5 + 1e-9 and flights[1].t[0] > 1.8 - 1e-9
    assert any("gyro has 1 gap(s)" in n for n in notes)


def test_non_finite_samples_are_a_gap_not_a_fill():
    flight = log_flight(seconds=4.0)
    log = _streams(flight)
    u = log.channels["commands"]
    values = u.values.copy()
    values[(u.t > 2.0) & (u.t < 2.3)] = np.nan  # PX4's disarmed actuator_motors
    flights, _ = streams.to_flights(_streams(flight, commands=Stream("motors", u.t, values)), "log", rate_hz=100.0)
    assert len(flights) == 2 and all(np.isfinite(f.u).all() for f in flights)


def test_zero_attitude_quaternions_are_left_out():
    flight = log_flight(seconds=4.0)
    q = _streams(flight).channels["attitude"]
    values = q.values.copy()
    values[(q.t > 2.0) & (q.t < 2.3)] = 0.0  # an Imu message without an orientation
    flights, _ = streams.to_flights(_streams(flight, attitude=Stream("imu", q.t, values)), "log", rate_hz=100.0)
    assert len(flights) == 2


@pytest.mark.parametrize("edit, message", [
    (lambda t: t.__setitem__(50, t[48]), r"log.bin: stream commands: clock runs backwards at sample 50 "),
    (lambda t: t.__setitem__(50, t[49]), r"clock repeats a time stamp at sample 50"),
])
def test_a_clock_that_does_not_advance_is_one_line(edit, message):
    flight = log_flight(seconds=2.0)
    u = _streams(flight).channels["commands"]
    t = u.t.copy()
    edit(t)
    with pytest.raises(DataError, match=message) as error:
        streams.to_flights(_streams(flight, commands=Stream("commands", t, u.values)), "log")
    assert "\n" not in str(error.value)


def test_a_missing_channel_is_one_line():
    log = _streams(log_flight(seconds=2.0))
    channels = {c: s for c, s in log.channels.items() if c != "velocity"}
    with pytest.raises(DataError, match=r"log.bin: no stream for velocity \(found: attitude, position"):
        streams.resample(Streams("log.bin", channels, (0.0, 1.0)))


def test_ned_frd_to_quadtcn_frames():
    pitch_up, east = 0.3, np.pi / 2
    # FRD-to-NED quaternions (w x y z) of a nose-up pitch and of a heading to the east
    ned = Rotation.from_euler("ZYX", [[0.0, pitch_up, 0.0], [east, 0.0, 0.0]]).as_quat()[:, [3, 0, 1, 2]]
    quat = streams.quaternion_from_ned_frd(ned)
    nose = Rotation.from_quat(quat).apply([1.0, 0.0, 0.0])
    assert nose[0, 2] > 0.29 and np.allclose(nose[1], [0.0, -1.0, 0.0])  # nose up; east is -y (y points west)
    # a climb (NED vz < 0) is up; a rate about FRD's y (nose up) is about quadtcn's y negated
    np.testing.assert_allclose(streams.from_ned_frd([[1.0, 2.0, -3.0]]), [[1.0, -2.0, 3.0]])


def _write_table(path, table):
    path.write_text("\n".join([",".join(COLUMNS)] + [",".join(map(repr, row)) for row in table.tolist()]) + "\n")
    return path


def test_rate_100_on_a_400_hz_csv_equals_rows_thinned_by_hand(tmp_path):
    flight = log_flight(seconds=6.0, dt=0.0025)
    table = flight.table()
    table[1:, 0] += np.random.default_rng(1).uniform(-2e-5, 2e-5, len(table) - 1)  # a logger's clock, 1 % of a step
    fast = readers.load_flights(_write_table(tmp_path / "fast.csv", table), rate_hz=100.0)
    thin = readers.load_flights(_write_table(tmp_path / "thin.csv", flight.table()[::4]))
    assert abs(fast.dt - 0.01) < 1e-9 and any("resampled to 100 Hz (given) from rows at 400 Hz" in n for n in fast.notes)
    spec = windowing.WindowSpec(20, 30, stride=5)
    a, b = windowing.make_windows(fast.flights, spec), windowing.make_windows(thin.flights, spec)
    assert len(a) == len(b) > 0
    got, want = windowing.gather(a, np.arange(len(a))), windowing.gather(b, np.arange(len(b)))
    # states: the clock's 20 us off the true sample times; commands held: at most one 400 Hz step late
    for key in want:
        width = want[key].shape[-1]
        commands = slice(12, 16) if width == 16 else slice(0, 4) if width == 4 else slice(0, 0)
        states = np.setdiff1d(np.arange(width), np.arange(width)[commands])
        np.testing.assert_allclose(got[key][..., states], want[key][..., states], atol=2e-4, err_msg=key)
        np.testing.assert_allclose(got[key][..., commands], want[key][..., commands], atol=0.01, err_msg=key)


def test_a_jittering_clock_is_resampled_not_rejected(tmp_path):
    flight = log_flight(seconds=6.0, dt=0.00988)
    table = flight.table()
    table[1:, 0] += np.random.default_rng(0).uniform(-1e-4, 1e-4, len(table) - 1)  # ~1 % of 9.88 ms
    result = readers.load_flights(_write_table(tmp_path / "cf.csv", table))
    (got,) = result.flights
    assert got.dt == pytest.approx(1 / 101) and any("resampled to 101 Hz" in n for n in result.notes)
    want = np.interp(got.t, table[:, 0], table[:, 4])
    np.testing.assert_allclose(got.pos[:, 0], want, atol=1e-9)  # onto the grid, not taken as uniform


def test_a_gap_in_a_csv_splits_it(tmp_path):
    table = log_flight(seconds=4.0).table()
    table[200:, 0] += 0.5
    result = readers.load_flights(_write_table(tmp_path / "gap.csv", table))
    assert [f.name for f in result.flights] == ["gap_seg1", "gap_seg2"] and [len(f) for f in result.flights] == [200, 200]
