"""Real logs as they come (quadtcn.data.logs, quadtcn.data.columns): NanoBench-layout CSVs built here, column
maps, segments, cuts, copies, and group splits (quadtcn.data.windowing.group_flights)."""

import shutil

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from quadtcn import cli, runspec
from quadtcn.data import columns, logs, windowing
from quadtcn.errors import ConfigError, DataError
from quadtcn.data.flight import COLUMNS
from quadtcn.data.readers import load_flights

NANOBENCH_HEADER = (
    "t,px,py,pz,qx,qy,qz,qw,roll,pitch,yaw,vx,vy,vz,wx_vicon,wy_vicon,wz_vicon,imu_acc_x,imu_acc_y,imu_acc_z,"
    "imu_gyro_x,imu_gyro_y,imu_gyro_z,motor_motor_m1,motor_motor_m2,motor_motor_m3,motor_motor_m4,"
    "est_stateEstimate_x,est_stateEstimate_y,est_stateEstimate_z,est_stateEstimate_vx,est_stateEstimate_vy,"
    "est_stateEstimate_vz,est_stateEstimate_ax,est_stateEstimate_ay,est_stateEstimate_az,att_stateEstimate_roll,"
    "att_stateEstimate_pitch,att_stateEstimate_yaw,att_stateEstimate_qx,att_stateEstimate_qy,att_stateEstimate_qz,"
    "att_stateEstimate_qw,sp_ctrltarget_x,sp_ctrltarget_y,sp_ctrltarget_z,sp_ctrltarget_yaw,pid_controller_roll,"
    "pid_controller_pitch,pid_controller_yaw,pid_controller_cmd_thrust,pwr_pm_vbat"
).split(",")
DT = 0.01


def trajectory(n=300, seed=0):
    """Known attitude (ZYX Euler, rad), its quaternion (scalar last), body and world rates (rad/s)."""
    rng = np.random.default_rng(seed)
    t = 1772422003.76 + np.arange(n) * DT  # epoch seconds, as NanoBench logs them
    s = np.arange(n) * DT
    w, phase = rng.uniform(1.0, 2.0, 3), rng.uniform(0, 2 * np.pi, 3)
    amp = np.array([0.5, 0.4, 1.5])
    euler = amp * np.sin(w * s[:, None] + phase)  # roll, pitch, yaw
    rates = amp * w * np.cos(w * s[:, None] + phase)
    roll, pitch = euler[:, 0], euler[:, 1]
    d_roll, d_pitch, d_yaw = rates.T
    body = np.stack([d_roll - d_yaw * np.sin(pitch),
                     d_pitch * np.cos(roll) + d_yaw * np.cos(pitch) * np.sin(roll),
                     -d_pitch * np.sin(roll) + d_yaw * np.cos(pitch) * np.cos(roll)], axis=1)
    rotation = Rotation.from_euler("ZYX", euler[:, ::-1])
    return t, euler, rotation.as_quat(), body, rotation.apply(body)


def nanobench_rows(n=300, seed=0, idle=(20, 20)):
    """[n, 51] NanoBench-layout table: motors idle (0) for the first / last ``idle`` rows."""
    t, euler, quat, body, _ = trajectory(n, seed)
    table = np.random.default_rng(seed + 1).normal(size=(n, len(NANOBENCH_HEADER)))
    col = {name: i for i, name in enumerate(NANOBENCH_HEADER)}
    table[:, col["t"]] = t
    table[:, [col[c] for c in ("qx", "qy", "qz", "qw")]] = quat
    table[:, [col[c] for c in ("roll", "pitch", "yaw")]] = euler
    table[:, [col[c] for c in ("wx_vicon", "wy_vicon", "wz_vicon")]] = body
    motors = [col[f"motor_motor_m{k}"] for k in range(1, 5)]
    table[:, motors] = 30000 + 1000 * np.sin(np.arange(n) / 7.0)[:, None]
    table[:idle[0], motors] = 0
    table[n - idle[1]:, motors] = 0
    return table, col


def write_log(path, table, header=NANOBENCH_HEADER, newline="\n"):
    lines = [",".join(header)] + [",".join(f"{v:.9f}" for v in row) for row in table]
    path.write_bytes((newline.join(lines) + newline).encode())
    return path


# ---------------------------------------------------------------- recognition, units, frames


def test_header_recognition():
    assert columns.recognise(NANOBENCH_HEADER) is columns.NANOBENCH
    assert columns.recognise(list(COLUMNS)) is None  # quadtcn's own layout wins
    assert columns.recognise(NANOBENCH_HEADER[:20]) is None


def test_nanobench_euler_is_radians_the_quaternions_zyx_euler(tmp_path):
    table, col = nanobench_rows()
    write_log(tmp_path / "B1_hover_rep1.csv", table)
    flight = load_flights(tmp_path / "B1_hover_rep1.csv").flights[0]
    _, euler, quat, body, _ = trajectory()
    np.testing.assert_allclose(flight.euler, euler[20:-20], atol=1e-8)
    np.testing.assert_allclose(columns.quaternion_to_euler(quat[20:-20]), flight.euler, atol=1e-8)
    np.testing.assert_allclose(flight.body_rate, body[20:-20], atol=1e-8)  # w*_vicon taken as body, unrotated
    assert flight.dt == pytest.approx(DT)


def test_body_rate_agreement_picks_the_body_frame():
    _, _, quat, body, world = trajectory(600)
    scores = logs.body_rate_agreement(quat, DT, {"body": body, "world": world})
    assert scores["body"] < 1e-4 < 1e-2 < scores["world"]
    rows = np.ones(600, dtype=bool)
    rows[:100] = False
    assert logs.body_rate_agreement(quat, DT, {"body": body}, rows=rows)["body"] < 1e-4


def test_user_map_degrees_scalar_first_world_rates(tmp_path):
    n = 200
    t, euler, quat, body, world = trajectory(n, seed=3)
    pos = np.random.default_rng(0).normal(size=(n, 3))
    vel = np.random.default_rng(1).normal(size=(n, 3))
    u = np.full((n, 4), 0.5)
    header = ["time_ms", "qw", "qx", "qy", "qz", "X", "Y", "Z", "wx", "wy", "wz", "vx", "vy", "vz", "m1", "m2", "m3", "m4"]
    data = np.concatenate([(t - t[0])[:, None] * 1000, quat[:, [3, 0, 1, 2]], pos * 1000, np.degrees(world), vel, u], 1)
    write_log(tmp_path / "log.csv", data, header)
    (tmp_path / "map.toml").write_text(
        '[columns]\nt = "time_ms"\nx = "X"\ny = "Y"\nz = "Z"\np = "wx"\nq = "wy"\nr = "wz"\n'
        'vx = "vx"\nvy = "vy"\nvz = "vz"\nu1 = "m1"\nu2 = "m2"\nu3 = "m3"\nu4 = "m4"\n'
        '[units]\ntime = "ms"\nrates = "deg/s"\nposition = "mm"\n[scale]\nvy = -1.0\n'
        '[frames]\nbody_rate = "world"\n[attitude]\nkind = "quaternion"\ncolumns = ["qw", "qx", "qy", "qz"]\n'
        'order = "scalar_first"\n[commands]\nrange = [0.0, 1.0]\n')
    flight = load_flights(tmp_path / "log.csv", column_map=tmp_path / "map.toml").flights[0]
    np.testing.assert_allclose(flight.euler, euler, atol=1e-6)
    np.testing.assert_allclose(flight.body_rate, body, atol=1e-5)
    np.testing.assert_allclose(flight.pos, pos, atol=1e-8)
    np.testing.assert_allclose(flight.vel, vel * [1, -1, 1], atol=1e-8)
    assert flight.dt == pytest.approx(DT)


# ---------------------------------------------------------------- trims, cuts, gaps, copies


def test_idle_rows_trimmed_with_a_note(tmp_path):
    write_log(tmp_path / "B1_hover_rep1.csv", nanobench_rows(idle=(20, 30))[0])
    result = load_flights(tmp_path)
    assert len(result.flights[0]) == 250 and result.origin == {"B1_hover_rep1": "B1_hover_rep1"}
    assert any("trimmed idle rows" in n and "20 at the start, 30 at the end" in n for n in result.notes)


def test_gap_splits_into_segments_and_drops_a_short_one(tmp_path):
    table, _ = nanobench_rows(400)
    table = np.delete(table, [150, 360], axis=0)  # two 20 ms gaps: segments of 130, 209 and 19 rows
    write_log(tmp_path / "B2_circle_rep1.csv", table)
    result = load_flights(tmp_path, min_samples=50)
    assert [(f.name, len(f)) for f in result.flights] == [("B2_circle_rep1_seg1", 130), ("B2_circle_rep1_seg2", 209)]
    assert set(result.origin.values()) == {"B2_circle_rep1"}
    assert any("2 time gap(s)" in n and "line 152" in n for n in result.notes)
    short = [n for n in result.notes if "dropped: shorter than 50" in n]
    assert len(short) == 1 and "B2_circle_rep1.csv: lines 361-379 (19 samples)" in short[0]


def test_out_of_range_commands_cut_with_rows_named(tmp_path):
    table, col = nanobench_rows(300)
    table[150:160, col["motor_motor_m3"]] = 4.8e6
    write_log(tmp_path / "B3_fig8_rep1.csv", table)
    result = load_flights(tmp_path)
    assert [len(f) for f in result.flights] == [130, 120]
    assert all(f.u.max() <= 65535 for f in result.flights)
    note = next(n for n in result.notes if "outside [0, 65535]" in n)
    assert "B3_fig8_rep1.csv: cut 10 rows" in note and "lines 152-161" in note


def test_copies_dropped_with_a_note_naming_both(tmp_path):
    table, _ = nanobench_rows()
    write_log(tmp_path / "a_rep1.csv", table)
    shutil.copy(tmp_path / "a_rep1.csv", tmp_path / "a_rep2.csv")
    write_log(tmp_path / "a_rep3.csv", table, newline="\r\n")  # same numbers, other bytes
    result = load_flights(tmp_path)
    assert [f.name for f in result.flights] == ["a_rep1"]
    assert any("a_rep2.csv: byte-identical copy of a_rep1.csv" in n for n in result.notes)
    assert any("a_rep3.csv: same numbers as a_rep1.csv" in n for n in result.notes)


def test_nothing_usable_names_files_and_reasons(tmp_path):
    write_log(tmp_path / "short.csv", nanobench_rows(60)[0])
    write_log(tmp_path / "ground.csv", nanobench_rows(60, idle=(60, 0))[0])
    with pytest.raises(DataError) as error:
        load_flights(tmp_path, min_samples=154)
    message = str(error.value)
    assert "\n" not in message and "no usable flights" in message
    assert "short.csv: lines" in message and "shorter than 154" in message and "ground.csv: no flight" in message


def test_one_usable_flight_and_a_short_one_says_which(tmp_path):
    write_log(tmp_path / "long.csv", nanobench_rows(300)[0])
    write_log(tmp_path / "tiny.csv", nanobench_rows(60)[0])
    dataset = runspec.load_dataset(str(tmp_path))
    with pytest.raises(DataError) as error:
        runspec.split_windows(dataset, windowing.WindowSpec(64, 90))
    message = str(error.value)
    assert "\n" not in message and "long" in message and "tiny: left out, 20 samples" in message


# ---------------------------------------------------------------- groups


def test_split_by_keeps_repetitions_and_segments_together():
    names = [f"{traj}_rep{k}" for traj in "abcdefghij" for k in (1, 2, 3)] + ["k_rep1_seg1", "k_rep1_seg2"]
    origin = {n: n.replace("_seg1", "").replace("_seg2", "") for n in names}
    groups = windowing.group_flights(names, origin, "_rep[0-9]+")
    assert groups["a_rep2"] == "a" and groups["k_rep1_seg2"] == "k"
    for seed in range(6):
        split = windowing.split_flights(names, seed=seed, groups=groups)
        parts = [{groups[n] for n in getattr(split, p)} for p in ("train", "val", "test")]
        assert not (parts[0] & parts[2]) and not (parts[0] & parts[1]) and not (parts[1] & parts[2])
        assert split == windowing.split_flights(names, seed=seed, groups=groups)  # deterministic
    by_segment = windowing.group_flights(names, origin, None)  # no regex: segments still one group
    assert by_segment["k_rep1_seg1"] == by_segment["k_rep1_seg2"] == "k_rep1"
    named = windowing.split_flights(names, groups=groups, test_names=["b_rep1", "k"])
    assert set(named.test) == {"b_rep1", "b_rep2", "b_rep3", "k_rep1_seg1", "k_rep1_seg2"}
    with pytest.raises(ConfigError, match=r"--split-by: '\(' is not a regular expression"):
        windowing.group_flights(names, origin, "(")


def test_prepare_groups_from_a_folder(tmp_path):
    for i, name in enumerate(["a_rep1", "a_rep2", "b_rep1", "b_rep2", "c_rep1", "c_rep2"]):
        table, _ = nanobench_rows(260, seed=i)
        if name == "c_rep2":
            table = np.delete(table, [120], axis=0)
        write_log(tmp_path / f"{name}.csv", table)
    dataset = runspec.load_dataset(str(tmp_path))
    # tails_below=0: whole groups only (held-back tails would put the training groups in val too)
    data = runspec.split_windows(dataset, windowing.WindowSpec(16, 16),
                                 runspec.SplitSpec(seed=1, split_by="_rep[0-9]+", tails_below=0))
    assert data.groups["c_rep2_seg1"] == data.groups["c_rep2_seg2"] == "c"
    parts = [{data.groups[n] for n in getattr(data.split, p)} for p in ("train", "val", "test")]
    assert sorted(map(len, parts)) == [1, 1, 1] and len(set.union(*parts)) == 3


# ---------------------------------------------------------------- bad maps


MINIMAL_MAP = ('[columns]\n' + "".join(f'{c} = "{c}"\n' for c in COLUMNS))


@pytest.mark.parametrize("text, error, words", [
    (MINIMAL_MAP.replace('p = "p"', 'p = "gyro_p"'), DataError, ["map.toml", "columns.p = 'gyro_p'", "not in the header"]),
    (MINIMAL_MAP + '[units]\nangles = "grad"\n', ConfigError, ["map.toml", "units.angles = 'grad'", "rad, deg"]),
    (MINIMAL_MAP + '[frames]\nbody_rate = "inertial"\n', ConfigError, ["map.toml", "frames.body_rate"]),
    (MINIMAL_MAP + '[units\n', ConfigError, ["map.toml", "not a valid TOML"]),
])
def test_bad_maps_one_line_and_exit_2(tmp_path, capsys, text, error, words):
    from conftest import random_table

    lines = [",".join(COLUMNS)] + [",".join(map(repr, row)) for row in random_table(40).tolist()]
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "f.csv").write_text("\n".join(lines) + "\n")
    (tmp_path / "map.toml").write_text(text)
    with pytest.raises(error) as raised:
        load_flights(tmp_path / "data" / "f.csv", column_map=tmp_path / "map.toml")
    assert "\n" not in str(raised.value) and all(w in str(raised.value) for w in words)
    assert cli.main(["inspect", str(tmp_path / "data" / "f.csv"), "--column-map", str(tmp_path / "map.toml")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "map.toml" in err


def test_inspect_lists_cuts_and_body_rate_agreement(tmp_path, capsys):
    table, col = nanobench_rows(300)
    table[150:160, col["motor_motor_m1"]] = -2.5e6
    write_log(tmp_path / "a_rep1.csv", table)
    shutil.copy(tmp_path / "a_rep1.csv", tmp_path / "a_rep2.csv")
    assert cli.main(["inspect", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "2 flights" in out and "a_rep1_seg1" in out and "byte-identical copy" in out
    assert "trimmed idle rows" in out and "lines 152-161" in out
    assert "body-rate agreement" in out and "best: wxyz_vicon as body" in out


def test_flags_and_results_record_groups():
    from types import SimpleNamespace

    from experiments import common, records

    args = common.parser("x", "doc").parse_args(["--split-by", "_rep[0-9]+", "--column-map", "m.toml"])
    assert (args.split_by, args.column_map) == ("_rep[0-9]+", "m.toml")
    train = cli._parser().parse_args(["train", "--model", "m", "--out", "o", "--split-by", "_r", "--column-map", "m"])
    assert (train.split_by, train.column_map) == ("_r", "m")
    groups = {"a_rep1": "a", "a_rep2": "a", "b_rep1": "b", "c_rep1": "c"}
    split = windowing.split_flights(list(groups), groups=groups, seed=0)
    setup = SimpleNamespace(source="s", dt=0.01, split=split, groups=groups, train=[], test=[],
                            recipe=SimpleNamespace(test_stride=10))
    record = records.dataset_record(setup)
    assert record["groups"] == {"a": ["a_rep1", "a_rep2"], "b": ["b_rep1"], "c": ["c_rep1"]}
    assert sorted(sum(record["group_split"].values(), [])) == ["a", "b", "c"]
