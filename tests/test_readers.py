"""Dataset readers and writers (quadtcn.data.readers): round trips and every bad-input message."""

import os

import h5py
import numpy as np
import pytest
import scipy.io

from conftest import random_table
from quadtcn.data.formats import pelican as pelican_format
from quadtcn.errors import DataError
from quadtcn.data.flight import COLUMNS, from_table
from quadtcn.data.readers import channel_ranges, load_flights, read_pelican_mat, write_csv, write_npz


def assert_same_flights(got, want):
    assert [f.name for f in got] == [f.name for f in want]
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g.table(), w.table())  # exact, not approximate
        assert g.dt == w.dt


def write_table_csv(path, table, columns=COLUMNS):
    lines = [",".join(columns)] + [",".join(repr(float(v)) for v in row) for row in table]
    path.write_text("\n".join(lines) + "\n")


# ---------------------------------------------------------------- CSV


def test_csv_round_trip_exact(tmp_path, flights):
    paths = write_csv(flights, tmp_path / "csv")
    assert [p.name for p in paths] == ["f0.csv", "f1.csv", "f2.csv"]
    result = load_flights(tmp_path / "csv")
    assert_same_flights(result.flights, flights)
    assert result.skipped == [] and result.source == str(tmp_path / "csv")
    assert result.dt == pytest.approx(0.01)
    assert not [p for p in (tmp_path / "csv").iterdir() if p.suffix == ".tmp"]


def test_csv_sorted_by_name_any_column_order_extra_columns(tmp_path):
    table = random_table(40, seed=3)
    order = list(reversed(COLUMNS)) + ["battery"]
    shuffled = np.concatenate([table[:, ::-1], np.full((40, 1), 12.0)], axis=1)
    write_table_csv(tmp_path / "b.csv", shuffled, order)
    write_table_csv(tmp_path / "a.csv", random_table(40, seed=4))
    (tmp_path / "notes.txt").write_text("ignored")
    result = load_flights(tmp_path)
    assert [f.name for f in result.flights] == ["a", "b"]
    np.testing.assert_array_equal(result.flights[1].table(), table)


def test_single_csv_file(tmp_path):
    write_table_csv(tmp_path / "one.csv", random_table(30))
    assert [f.name for f in load_flights(tmp_path / "one.csv").flights] == ["one"]


def test_overwrite_is_atomic_and_leaves_no_temp(tmp_path, make_flight):
    write_csv([make_flight(30, name="x")], tmp_path)
    write_csv([make_flight(40, name="x")], tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.csv"]
    assert len(load_flights(tmp_path).flights[0]) == 40


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda t: t.__setitem__((4, COLUMNS.index("x")), np.nan), r"bad.csv: line 6, column 'x': nan is not a finite number"),
        (lambda t: t.__setitem__((2, 16), np.inf), r"bad.csv: line 4, column 'u4': inf is not a finite number"),
        (lambda t: t.__setitem__((8, 0), t[6, 0]), r"bad.csv: line 10: time stamps not increasing"),
    ],
)
def test_csv_bad_values_name_file_and_line(tmp_path, edit, message):
    table = random_table(20)
    edit(table)
    write_table_csv(tmp_path / "bad.csv", table)
    with pytest.raises(DataError, match=message):
        load_flights(tmp_path)


def write_csv_with_cell(path, row: int, column: str, text: str, blank_lines_at: int | None = None) -> None:
    """A valid 10-row CSV with data row ``row`` (0-based) of ``column`` replaced by ``text``,
    optionally with two blank lines inserted before file line ``blank_lines_at`` (0-based)."""
    write_table_csv(path, random_table(10))
    lines = path.read_text().splitlines()
    cells = lines[row + 1].split(",")
    cells[COLUMNS.index(column)] = text
    lines[row + 1] = ",".join(cells)
    if blank_lines_at is not None:
        lines[blank_lines_at:blank_lines_at] = ["", ""]
    path.write_text("\n".join(lines))


def test_csv_non_numeric_cell(tmp_path):
    write_csv_with_cell(tmp_path / "bad.csv", 2, "pitch", "abc")
    with pytest.raises(DataError, match=r"bad.csv: line 4, column 'pitch': 'abc' is not a number$"):
        load_flights(tmp_path)


def test_csv_empty_cell(tmp_path):
    write_table_csv(tmp_path / "bad.csv", random_table(10))
    text = (tmp_path / "bad.csv").read_text().splitlines()
    text[1] = "," + text[1].split(",", 1)[1]
    (tmp_path / "bad.csv").write_text("\n".join(text))
    with pytest.raises(DataError, match=r"bad.csv: line 2, column 't': '' is not a number"):
        load_flights(tmp_path)


def test_csv_missing_column(tmp_path):
    columns = [c for c in COLUMNS if c != "vz"]
    write_table_csv(tmp_path / "bad.csv", np.delete(random_table(10), COLUMNS.index("vz"), axis=1), columns)
    with pytest.raises(DataError, match=r"bad.csv: missing column\(s\) 'vz'"):
        load_flights(tmp_path)


def test_csv_duplicate_column(tmp_path):
    write_table_csv(tmp_path / "bad.csv", random_table(10)[:, [0] + list(range(17))], ("t",) + COLUMNS)
    with pytest.raises(DataError, match=r"bad.csv: column\(s\) 't' appear more than once"):
        load_flights(tmp_path)


def test_csv_ragged_row(tmp_path):
    write_table_csv(tmp_path / "bad.csv", random_table(10))
    with open(tmp_path / "bad.csv", "a") as handle:
        handle.write("1.0,2.0\n")
    with pytest.raises(DataError, match=r"bad.csv: line 12 has 2 cells, the header has 17"):
        load_flights(tmp_path)


def test_csv_errors_name_the_file_line_past_blank_lines(tmp_path):
    write_csv_with_cell(tmp_path / "bad.csv", 4, "vx", "nan", blank_lines_at=2)  # the bad row is now on line 8
    with pytest.raises(DataError, match=r"bad.csv: line 8, column 'vx': nan is not a finite number"):
        load_flights(tmp_path)


def test_csv_empty_file(tmp_path):
    (tmp_path / "bad.csv").write_text("")
    with pytest.raises(DataError, match=r"bad.csv: empty file"):
        load_flights(tmp_path)


def test_csv_header_only(tmp_path):
    (tmp_path / "bad.csv").write_text(",".join(COLUMNS) + "\n")
    with pytest.raises(DataError, match=r"bad.csv: a flight needs at least 2 samples, got 0"):
        load_flights(tmp_path)


# ---------------------------------------------------------------- dataset-level checks


def test_path_missing(tmp_path):
    with pytest.raises(DataError, match=r"nope: no such file or directory"):
        load_flights(tmp_path / "nope")
    with pytest.raises(DataError, match=r"no such file"):
        load_flights(tmp_path / "nope", skip_bad=True)


def test_no_flights_found(tmp_path):
    (tmp_path / "readme.md").write_text("x")
    with pytest.raises(DataError, match=r"no flights found"):
        load_flights(tmp_path, skip_bad=True)


def test_unsupported_file_type(tmp_path):
    (tmp_path / "data.parquet").write_text("x")
    with pytest.raises(DataError, match=r"data.parquet: unsupported file type '.parquet'"):
        load_flights(tmp_path / "data.parquet")


def test_mixed_sample_rates(tmp_path, make_flight):
    write_csv([make_flight(30, 0.01, 0, "a"), make_flight(30, 0.02, 1, "b")], tmp_path)
    with pytest.raises(DataError, match=r"b.csv: b: sample interval 0.02 s differs from a's 0.01 s"):
        load_flights(tmp_path)
    result = load_flights(tmp_path, skip_bad=True)
    assert [f.name for f in result.flights] == ["a"]
    assert result.skipped[0][0].endswith("b.csv") and "sample interval" in result.skipped[0][1]


def test_min_samples(tmp_path, make_flight):
    write_csv([make_flight(100, name="long"), make_flight(50, name="short")], tmp_path)
    with pytest.raises(DataError, match=r"short.csv: flight 'short' has 50 samples, needs at least 80"):
        load_flights(tmp_path, min_samples=80)
    assert len(load_flights(tmp_path, min_samples=50).flights) == 2


def test_duplicate_flight_names(tmp_path, make_flight):
    flight = make_flight(30, name="same")
    write_csv([flight], tmp_path)
    np.savez(tmp_path / "same.npz", **dict(zip(COLUMNS, flight.table().T)))
    with pytest.raises(DataError, match=r"same.npz: flight name 'same' already used by .*same.csv"):
        load_flights(tmp_path)


def test_skip_bad_reports_each_skipped_file(tmp_path, make_flight):
    write_csv([make_flight(30, name="good")], tmp_path)
    (tmp_path / "empty.csv").write_text("")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    result = load_flights(tmp_path, skip_bad=True)
    assert [f.name for f in result.flights] == ["good"]
    reasons = dict(result.skipped)
    assert set(os.path.basename(k) for k in reasons) == {"empty.csv", "junk.npz"}
    assert any("empty file" in r for r in reasons.values())
    assert any("cannot read as .npz" in r for r in reasons.values())
    with pytest.raises(DataError, match=r"empty.csv: empty file"):
        load_flights(tmp_path)


def test_skip_bad_with_nothing_left_raises(tmp_path):
    (tmp_path / "a.csv").write_text("")
    (tmp_path / "b.csv").write_text("t\n")
    with pytest.raises(DataError, match=r"no usable flights \(2 skipped; first: .*a.csv: empty file"):
        load_flights(tmp_path, skip_bad=True)


# ---------------------------------------------------------------- npz


def test_npz_many_round_trip_exact_keeps_order(tmp_path, make_flight):
    flights = [make_flight(60, 0.005, s, n) for s, n in enumerate(["zeta", "alpha", "mid"])]
    write_npz(flights, tmp_path / "set.npz")
    result = load_flights(tmp_path / "set.npz")
    assert_same_flights(result.flights, flights)
    with np.load(tmp_path / "set.npz") as data:
        assert "alpha/vx" in data.files and "__flights__" in data.files
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set.npz"]


def test_npz_single_flight_and_folder(tmp_path):
    tables = {name: random_table(25, seed=i) for i, name in enumerate(["b", "a"])}
    for name, table in tables.items():
        np.savez(tmp_path / f"{name}.npz", **dict(zip(COLUMNS, table.T)), extra=np.zeros(3))
    single = load_flights(tmp_path / "b.npz")
    np.testing.assert_array_equal(single.flights[0].table(), tables["b"])
    folder = load_flights(tmp_path)
    assert [f.name for f in folder.flights] == ["a", "b"]


def test_npz_missing_key(tmp_path):
    columns = dict(zip(COLUMNS, random_table(10).T))
    del columns["q"]
    np.savez(tmp_path / "bad.npz", **columns)
    with pytest.raises(DataError, match=r"bad.npz: missing key\(s\) 'q'"):
        load_flights(tmp_path / "bad.npz")


def test_npz_bad_shapes_and_nan(tmp_path, make_flight):
    columns = dict(zip(COLUMNS, random_table(10).T))
    columns["z"] = columns["z"][:9]
    np.savez(tmp_path / "ragged.npz", **columns)
    with pytest.raises(DataError, match=r"ragged.npz: columns have different lengths"):
        load_flights(tmp_path / "ragged.npz")
    columns["z"] = np.zeros((10, 2))
    np.savez(tmp_path / "wide.npz", **columns)
    with pytest.raises(DataError, match=r"wide.npz: key 'z' must be a 1-D numeric array"):
        load_flights(tmp_path / "wide.npz")
    flights = [make_flight(20, name="ok"), make_flight(20, seed=1, name="broken")]
    write_npz(flights, tmp_path / "many.npz")
    with np.load(tmp_path / "many.npz") as data:
        arrays = {k: data[k] for k in data.files}
    arrays["broken/r"][7] = np.nan
    np.savez(tmp_path / "many.npz", **arrays)
    with pytest.raises(DataError, match=r"many.npz \[broken\]: row 8, column 'r': nan"):
        load_flights(tmp_path / "many.npz")
    result = load_flights(tmp_path / "many.npz", skip_bad=True)
    assert [f.name for f in result.flights] == ["ok"]
    assert result.skipped[0][0].endswith("many.npz [broken]")


def test_npz_corrupt(tmp_path):
    (tmp_path / "bad.npz").write_bytes(b"garbage")
    with pytest.raises(DataError, match=r"bad.npz: cannot read as .npz"):
        load_flights(tmp_path / "bad.npz")


def test_writers_reject_bad_names(tmp_path, make_flight):
    with pytest.raises(DataError, match="appears more than once"):
        write_npz([make_flight(10, name="a"), make_flight(10, name="a")], tmp_path / "x.npz")
    with pytest.raises(DataError, match="cannot be used"):
        write_csv([make_flight(10, name="a/b")], tmp_path)
    with pytest.raises(DataError, match="no flights"):
        write_csv([], tmp_path)


def test_channel_ranges(flights):
    ranges = channel_ranges(flights)
    assert set(ranges) == set(COLUMNS[1:])
    all_vx = np.concatenate([f.vel[:, 0] for f in flights])
    assert ranges["vx"] == (all_vx.min(), all_vx.max())
    assert ranges["u1"][0] <= ranges["u1"][1]


# ---------------------------------------------------------------- Pelican .mat


def pelican_fields(n, seed, extra_rows=0):
    """One flight's struct fields in the Pelican layout, and the [n, 17] table it should read as."""
    table = random_table(n, 0.01, seed)
    pad = lambda a: np.concatenate([a, np.full((extra_rows, a.shape[1]), 7.0)]) if extra_rows else a
    fields = {
        "Pos": pad(table[:, 4:7]),
        "Vel": pad(table[:, 10:13]),
        "Euler": pad(table[:, 1:4]),
        "Euler_Rates": pad(np.zeros((n, 3))),
        "pqr": pad(table[:, 7:10]),
        "Motors": pad(np.round(table[:, 13:17])),
        "Motors_CMD": pad(table[:, 13:17]),
        "len": np.array([[float(n)]]),
    }
    table[:, 0] = np.arange(n) * 0.01
    return fields, table


def write_pelican_cells(path, structs):
    cell = np.empty((1, len(structs)), dtype=object)
    for i, fields in enumerate(structs):
        cell[0, i] = fields
    scipy.io.savemat(path, {"flights": cell, "mean_values": np.zeros((1, 3))})


@pytest.fixture
def pelican(tmp_path):
    """A 3-flight cell-array .mat file (one flight with fields longer than len) and the tables."""
    parts = [pelican_fields(300, 0), pelican_fields(280, 1, extra_rows=3), pelican_fields(320, 2)]
    path = tmp_path / "AscTec_Pelican_Flight_Dataset.mat"
    write_pelican_cells(path, [fields for fields, _ in parts])
    return path, [table for _, table in parts]


def test_pelican_cells(pelican):
    path, tables = pelican
    result = load_flights(path)
    assert [f.name for f in result.flights] == ["flight_00", "flight_01", "flight_02"]
    assert result.dt == pytest.approx(0.01)
    for flight, table in zip(result.flights, tables):
        np.testing.assert_allclose(flight.table(), table, rtol=0, atol=1e-12)
    # Vel is aligned on the same row as Pos (no one-step offset), extra rows past len are dropped.
    assert len(result.flights[1]) == 280
    np.testing.assert_array_equal(result.flights[1].vel, tables[1][:, 10:13])
    assert read_pelican_mat(path).flights[2].name == "flight_02"


@pytest.mark.parametrize(
    "options", [{"squeeze_me": True}, {"struct_as_record": False}, {"squeeze_me": True, "struct_as_record": False}]
)
def test_pelican_loadmat_shape_conventions(pelican, options):
    path, tables = pelican
    records = pelican_format._mat5_records(path, **options)
    assert len(records) == 3
    flight = pelican_format._pelican_flight(records[1], "flight_01", path)
    np.testing.assert_array_equal(flight.vel, tables[1][:, 10:13])


def test_pelican_struct_array(tmp_path):
    parts = [pelican_fields(200, 5), pelican_fields(210, 6)]
    names = list(parts[0][0])
    array = np.zeros((1, 2), dtype=[(n, object) for n in names])
    for i, (fields, _) in enumerate(parts):
        for n in names:
            array[0, i][n] = fields[n]
    scipy.io.savemat(tmp_path / "s.mat", {"flights": array})
    result = load_flights(tmp_path / "s.mat")
    np.testing.assert_array_equal(result.flights[1].pos, parts[1][1][:, 4:7])


def test_pelican_v73_hdf5(tmp_path):
    parts = [pelican_fields(150, 7), pelican_fields(160, 8, extra_rows=2)]
    path = tmp_path / "v73.mat"
    with h5py.File(path, "w") as file:
        refs = []
        for i, (fields, _) in enumerate(parts):
            group = file.create_group(f"#refs#/{i}")
            for name, value in fields.items():
                group[name] = np.asarray(value).T  # MATLAB v7.3 stores column-major: k x N
            refs.append(group.ref)
        file.create_dataset("flights", data=np.array(refs, dtype=h5py.ref_dtype).reshape(2, 1))
    result = load_flights(path)
    assert [len(f) for f in result.flights] == [150, 160]
    np.testing.assert_array_equal(result.flights[1].u, parts[1][1][:, 13:17])


def test_pelican_missing_field_and_skip(tmp_path):
    good, _ = pelican_fields(100, 0)
    bad, _ = pelican_fields(100, 1)
    del bad["Motors_CMD"]
    write_pelican_cells(tmp_path / "p.mat", [good, bad])
    with pytest.raises(DataError, match=r"p.mat flight_01: missing field\(s\) 'Motors_CMD'"):
        load_flights(tmp_path / "p.mat")
    result = load_flights(tmp_path / "p.mat", skip_bad=True)
    assert [f.name for f in result.flights] == ["flight_00"]
    assert result.skipped[0][0].endswith("p.mat flight_01") and "Motors_CMD" in result.skipped[0][1]


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda f: f.__setitem__("Vel", f["Vel"][:90]), r"flight_00: field\(s\) shorter than len=100: \{'Vel': 90\}"),
        (lambda f: f.__setitem__("pqr", f["pqr"][:, :2]), r"flight_00: field 'pqr' must be N x 3, got shape \(100, 2\)"),
        (lambda f: f["Euler"].__setitem__((41, 2), np.nan), r"flight_00: row 42, column 'yaw': nan"),
        (lambda f: f.__setitem__("len", np.array([[2.5]])), r"flight_00: field 'len' must be one non-negative integer"),
        (lambda f: f.__setitem__("Pos", "text"), r"flight_00: field 'Pos' is not numeric"),
    ],
)
def test_pelican_bad_fields(tmp_path, edit, message):
    fields, _ = pelican_fields(100, 0)
    edit(fields)
    write_pelican_cells(tmp_path / "p.mat", [fields])
    with pytest.raises(DataError, match=message):
        load_flights(tmp_path / "p.mat")


def test_pelican_no_flights_variable_and_corrupt(tmp_path):
    scipy.io.savemat(tmp_path / "other.mat", {"mean_values": np.zeros(3)})
    with pytest.raises(DataError, match=r"other.mat: no variable 'flights' \(variables: mean_values\)"):
        load_flights(tmp_path / "other.mat")
    (tmp_path / "junk.mat").write_bytes(b"\x00" * 200)
    with pytest.raises(DataError, match=r"junk.mat: cannot read as a MATLAB file"):
        load_flights(tmp_path / "junk.mat")


def test_pelican_min_samples(pelican):
    path, _ = pelican
    with pytest.raises(DataError, match=r"flight_01: flight 'flight_01' has 280 samples, needs at least 290"):
        load_flights(path, min_samples=290)


def test_pelican_without_len_field(tmp_path):
    fields, table = pelican_fields(50, 0)
    del fields["len"]
    write_pelican_cells(tmp_path / "p.mat", [fields])
    np.testing.assert_array_equal(load_flights(tmp_path / "p.mat").flights[0].pos, table[:, 4:7])
    fields["Vel"] = fields["Vel"][:49]
    write_pelican_cells(tmp_path / "p.mat", [fields])
    with pytest.raises(DataError, match=r"no 'len' field and fields have different row counts"):
        load_flights(tmp_path / "p.mat")


def test_from_table_used_for_csv_matches(tmp_path):
    table = random_table(30, seed=9)
    write_table_csv(tmp_path / "x.csv", table)
    np.testing.assert_array_equal(load_flights(tmp_path).flights[0].table(), from_table("x", table).table())


def test_pelican_flights_not_cells_or_empty(tmp_path):
    scipy.io.savemat(tmp_path / "num.mat", {"flights": np.zeros((2, 2))})
    with pytest.raises(DataError, match=r"num.mat: 'flights' must be a cell array or struct array"):
        load_flights(tmp_path / "num.mat")
    scipy.io.savemat(tmp_path / "empty.mat", {"flights": np.empty((1, 0), dtype=object)})
    with pytest.raises(DataError, match=r"empty.mat: no flights found$"):
        load_flights(tmp_path / "empty.mat")


def test_npz_object_array_is_a_data_error(tmp_path):
    columns = dict(zip(COLUMNS, random_table(10).T))
    columns["x"] = np.array([None] * 10, dtype=object)
    np.savez(tmp_path / "obj.npz", **columns)
    with pytest.raises(DataError, match=r"obj.npz: cannot read as .npz"):
        load_flights(tmp_path / "obj.npz")


def test_csv_with_byte_order_mark(tmp_path):
    write_table_csv(tmp_path / "bom.csv", random_table(10))
    (tmp_path / "bom.csv").write_bytes(b"\xef\xbb\xbf" + (tmp_path / "bom.csv").read_bytes())
    assert len(load_flights(tmp_path).flights[0]) == 10


def test_pelican_v73_struct_array(tmp_path):
    parts = [pelican_fields(120, 3), pelican_fields(130, 4)]
    path = tmp_path / "v73s.mat"
    with h5py.File(path, "w") as file:
        group = file.create_group("flights")
        for name in parts[0][0]:
            refs = []
            for i, (fields, _) in enumerate(parts):
                file[f"#refs#/{name}{i}"] = np.asarray(fields[name]).T
                refs.append(file[f"#refs#/{name}{i}"].ref)
            group.create_dataset(name, data=np.array(refs, dtype=h5py.ref_dtype).reshape(2, 1))
    result = load_flights(path)
    np.testing.assert_array_equal(result.flights[1].body_rate, parts[1][1][:, 7:10])
    assert [len(f) for f in result.flights] == [120, 130]
