"""Flight construction and validation (quadtcn.data.flight)."""

import numpy as np
import pytest

from conftest import random_table
from quadtcn.errors import DataError
from quadtcn.data.flight import COLUMNS, STATE_DIM, check_same_rate, from_table


def test_from_table_fields_and_layout():
    table = random_table(50, 0.02, seed=1)
    flight = from_table("a", table)
    assert len(flight) == 50 and flight.name == "a"
    assert flight.dt == pytest.approx(0.02)
    assert flight.states.shape == (50, STATE_DIM)
    np.testing.assert_array_equal(flight.table(), table)
    np.testing.assert_array_equal(flight.euler, table[:, 1:4])
    np.testing.assert_array_equal(flight.vel, table[:, 10:13])
    np.testing.assert_array_equal(flight.u, table[:, 13:17])
    assert flight.duration_s == pytest.approx(1.0)


def test_wrong_shape_names_source():
    with pytest.raises(DataError, match=r"^data.csv: expected 17 columns"):
        from_table("a", np.zeros((5, 16)), source="data.csv")


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_names_row_and_column(value):
    table = random_table(20)
    table[6, COLUMNS.index("vy")] = value
    with pytest.raises(DataError, match=r"^f.csv: row 7, column 'vy': .* not a finite number"):
        from_table("f", table, source="f.csv")


def test_time_not_increasing_names_row():
    table = random_table(20)
    table[10, 0] = table[9, 0]
    with pytest.raises(DataError, match=r"^f: row 11: time stamps not increasing"):
        from_table("f", table)


def test_time_not_uniform_names_row():
    table = random_table(20)
    table[12:, 0] += 0.002  # one 20 % longer step
    with pytest.raises(DataError, match=r"row 13: .*sampling not uniform"):
        from_table("f", table)


def test_jitter_within_tolerance_is_accepted():
    table = random_table(20)
    table[5, 0] += 0.00004  # 0.4 % of dt
    assert from_table("f", table).dt == pytest.approx(0.01)


def test_too_few_samples():
    with pytest.raises(DataError, match="at least 2 samples, got 1"):
        from_table("f", random_table(1))


def test_check_same_rate(make_flight):
    a, b = make_flight(30, 0.01, 0, "a"), make_flight(30, 0.01, 1, "b")
    assert check_same_rate([a, b]) == pytest.approx(0.01)
    c = make_flight(30, 0.02, 2, "c")
    with pytest.raises(DataError, match=r"^c: sample interval 0.02 s differs from a's 0.01 s"):
        check_same_rate([a, b, c])
    with pytest.raises(DataError, match="no flights"):
        check_same_rate([])
