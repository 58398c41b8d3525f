"""Windows, batches, splits and normalisation (quadtcn.windows)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadtcn.errors import ConfigError, DataError
from quadtcn.data.windowing import Split, WindowSpec, epoch_permutation, evaluation_starts, evaluation_windows, fit_normalization, gather, iterate_batches, make_batch, make_windows, parse_steps, split_flights, subsample

BATCH_KEYS = {"inputs", "past_states", "past_commands", "future_commands", "last_state", "future_states", "targets"}


def naive_window(flight, t0, p, f):
    """The batch entries of one window, sliced directly from the flight (t0 local)."""
    states, u = flight.states, flight.u
    return {
        "past_states": states[t0 - p + 1 : t0 + 1],
        "past_commands": u[t0 - p + 1 : t0 + 1],
        "future_commands": u[t0 + 1 : t0 + f + 1],
        "last_state": states[t0],
        "future_states": states[t0 + 1 : t0 + f + 1],
        "targets": np.concatenate([flight.body_rate, flight.vel], axis=1)[t0 + 1 : t0 + f + 1],
    }


def test_make_batch_equals_gather_and_rejects_bad_input(flights):
    """Live data (no targets) gives the batch gather gives, batched or as one window."""
    p, f = 12, 9
    windows = make_windows(flights, WindowSpec(p, f))
    ref = gather(windows, np.array([3, 70]))
    live = make_batch(ref["past_states"], ref["past_commands"], ref["future_commands"])
    assert set(live) == BATCH_KEYS - {"future_states", "targets"}
    for key, value in live.items():
        np.testing.assert_array_equal(np.asarray(value), ref[key], err_msg=key)
    one = make_batch(ref["past_states"][1], ref["past_commands"][1], ref["future_commands"][1])
    np.testing.assert_array_equal(np.asarray(one["inputs"]), ref["inputs"][1:])
    xs, us, fu = ref["past_states"][0], ref["past_commands"][0], ref["future_commands"][0]
    with pytest.raises(DataError, match=r"past_commands has shape \(11, 4\), expected \(12, 4\)"):
        make_batch(xs, us[1:], fu)
    with pytest.raises(DataError, match="leading batch axis"):
        make_batch(xs, us, fu[None])
    with pytest.raises(DataError, match=r"past_states has shape \(12, 11\)"):
        make_batch(xs[:, :11], us, fu)
    bad = fu.copy()
    bad[4, 2] = np.nan
    with pytest.raises(DataError, match=r"future_commands has NaN or inf at index \(4, 2\)"):
        make_batch(xs, us, bad)
    with pytest.raises(DataError, match=r"future_commands has NaN or inf at index \(4, 2\)"):
        make_batch(jnp.asarray(xs), us, jnp.asarray(bad))
    # inside jit, with the past as captured jax arrays and the commands traced (an MPC loop)
    jxs, jus = jnp.asarray(xs), jnp.asarray(us)
    inputs = jax.jit(lambda u: make_batch(jxs, jus, u)["inputs"])(jnp.asarray(fu))
    np.testing.assert_array_equal(np.asarray(inputs), ref["inputs"][:1])


@pytest.mark.parametrize("p, f, stride", [(8, 5, 1), (16, 30, 7), (1, 1, 3)])
def test_window_counts_and_bounds(flights, p, f, stride):
    windows = make_windows(flights, WindowSpec(p, f, stride))
    expected = sum(len(range(p - 1, len(fl) - f, stride)) for fl in flights)
    assert len(windows) == expected
    for k, flight in enumerate(flights):
        local = windows.starts[windows.flight_ids == k] - windows.offsets[k]
        assert local.min() == p - 1 and local.max() + f <= len(flight) - 1
        assert local.max() + f + stride > len(flight) - 1  # the last window that fits is kept
        assert np.all(np.diff(local) == stride)


def test_gather_equals_naive_slice_and_shapes(flights):
    p, f = 12, 9
    windows = make_windows(flights, WindowSpec(p, f))
    idx = np.array([0, len(windows) - 1, 200, 57, 57, 400])
    batch = gather(windows, idx)
    assert set(batch) == BATCH_KEYS
    shapes = {k: v.shape for k, v in batch.items()}
    assert shapes == {
        "inputs": (6, p + f, 16),
        "past_states": (6, p, 12),
        "past_commands": (6, p, 4),
        "future_commands": (6, f, 4),
        "last_state": (6, 12),
        "future_states": (6, f, 12),
        "targets": (6, f, 6),
    }
    assert all(v.dtype == np.float32 for v in batch.values())
    for b, i in enumerate(idx):
        k = windows.flight_ids[i]
        t0 = windows.starts[i] - windows.offsets[k]
        want = naive_window(flights[k], t0, p, f)
        for key, value in want.items():
            np.testing.assert_allclose(batch[key][b], value, rtol=1e-6, atol=1e-5, err_msg=key)
        assert windows.flight_names([i]) == [flights[k].name]


def test_augmented_input_is_causal(flights):
    p, f = 10, 6
    windows = make_windows(flights, WindowSpec(p, f))
    batch = gather(windows, np.arange(0, len(windows), 11))
    inputs = batch["inputs"]
    assert np.all(inputs[:, p:, :12] == 0.0)  # future states never leak in
    np.testing.assert_array_equal(inputs[:, :p, :12], batch["past_states"])
    np.testing.assert_array_equal(inputs[:, :p, 12:], batch["past_commands"])
    np.testing.assert_array_equal(inputs[:, p:, 12:], batch["future_commands"])
    np.testing.assert_array_equal(batch["last_state"], batch["past_states"][:, -1])
    assert np.any(batch["future_states"] != 0.0)


def test_windows_do_not_materialise(make_flight):
    flight = make_flight(5000, name="long")
    windows = make_windows([flight], WindowSpec(64, 90))
    stored = sum(a.nbytes for a in (windows.states, windows.commands, windows.starts, windows.flight_ids))
    materialised = len(windows) * (64 + 90) * 16 * 4
    assert stored < materialised / 50
    assert stored < 5000 * (16 * 4 + 8 + 4) + 1000
    thin = subsample(windows, max_windows=10)
    assert thin.states is windows.states  # thinning shares the flight arrays


def test_flights_shorter_than_window_are_named(make_flight):
    """Every flight too short for one window is named with its length, and the length it needed;
    past a few, the rest are counted."""
    flights = [make_flight(100, name="ok"), make_flight(20, name="tiny"), make_flight(23, name="almost")]
    with pytest.raises(DataError, match=r"^2 of 3 flight\(s\) shorter than one window of P \+ F = 24 samples "
                                        r"\(16 past \+ 8 future\): tiny \(20 samples\), almost \(23 samples\)$"):
        make_windows(flights, WindowSpec(16, 8))
    many = [make_flight(10 + k, name=f"s{k}") for k in range(7)]
    with pytest.raises(DataError, match=r"val split: 7 of 7 flight.*: s0 \(10 samples\), s1 \(11 samples\), "
                                        r"s2 \(12 samples\), s3 \(13 samples\) and 3 more$"):
        evaluation_windows(many, WindowSpec(16, 8), test_stride=2, part="val split")
    with pytest.raises(DataError, match=r"^test split: no flights to cut into windows of P \+ F = 24 samples"):
        make_windows([], WindowSpec(16, 8), part="test split")
    assert len(make_windows([make_flight(24, name="exact")], WindowSpec(16, 8))) == 1  # P + F samples: one window


def test_window_spec_validation():
    assert WindowSpec(4, 5).window_steps == 9
    for bad in [(0, 5), (4, -1), (4, 5, 0), (4.0, 5)]:
        with pytest.raises(ConfigError, match="must be a positive integer"):
            WindowSpec(*bad)


def test_gather_bad_index(flights):
    windows = make_windows(flights, WindowSpec(4, 4))
    with pytest.raises(DataError, match="out of range"):
        gather(windows, np.array([len(windows)]))
    with pytest.raises(DataError, match="1-D integer"):
        gather(windows, np.array([0.5]))


def test_evaluation_starts_and_windows(flights):
    np.testing.assert_array_equal(evaluation_starts(20, 5, 4, 3), [4, 7, 10, 13])
    assert evaluation_starts(8, 5, 4).size == 0
    windows = evaluation_windows(flights, WindowSpec(5, 4, stride=1), test_stride=10)
    assert windows.spec.stride == 10
    assert np.all(np.diff(windows.starts[windows.flight_ids == 0]) == 10)


@pytest.mark.parametrize(
    "text, dt, steps", [("64", 0.01, 64), (64, 0.01, 64), ("0.64s", 0.01, 64), (" 0.9 s", 0.01, 90), ("0.006s", 0.01, 1), ("1e-1s", 0.02, 5)]
)
def test_parse_steps(text, dt, steps):
    assert parse_steps(text, dt) == steps


@pytest.mark.parametrize("text", ["0", "-3", "abc", "0.004s", "1.5", "", "s", True])
def test_parse_steps_rejects(text):
    with pytest.raises(ConfigError, match=r"step count|at least 1"):
        parse_steps(text, 0.01)


def test_iterate_batches_deterministic_and_complete():
    batches = list(iterate_batches(103, 10, seed=1, epoch=2))
    assert len(batches) == 10 and all(b.shape == (10,) for b in batches)
    again = list(iterate_batches(103, 10, seed=1, epoch=2))
    assert all(np.array_equal(a, b) for a, b in zip(batches, again))
    other = np.concatenate(list(iterate_batches(103, 10, seed=1, epoch=3)))
    assert not np.array_equal(np.concatenate(batches), other)
    full = np.concatenate(list(iterate_batches(103, 10, seed=1, epoch=2, drop_last=False)))
    assert sorted(full.tolist()) == list(range(103))
    np.testing.assert_array_equal(full, epoch_permutation(103, 1, 2))
    ordered = list(iterate_batches(25, 10, seed=0, epoch=0, shuffle=False, drop_last=False))
    np.testing.assert_array_equal(ordered[-1], [20, 21, 22, 23, 24])
    with pytest.raises(ConfigError, match="batch_size"):
        next(iterate_batches(10, 0, seed=0, epoch=0))


def test_subsample(flights):
    windows = make_windows(flights, WindowSpec(4, 4))
    every = subsample(windows, every=5)
    np.testing.assert_array_equal(every.starts, windows.starts[::5])
    capped = subsample(windows, max_windows=7)
    assert len(capped) == 7 and capped.starts[0] == windows.starts[0] and capped.starts[-1] == windows.starts[-1]
    np.testing.assert_array_equal(subsample(windows, max_windows=7).starts, capped.starts)
    assert len(subsample(windows, max_windows=10**6)) == len(windows)
    with pytest.raises(ConfigError, match="every"):
        subsample(windows, every=0)


NAMES = [f"flight_{i:02d}" for i in range(54)]


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_split_default_sizes_disjoint_deterministic(seed):
    split = split_flights(NAMES, seed=seed)
    assert len(split.test) == 5 and len(split.val) == 5 and len(split.train) == 44
    parts = [set(split.train), set(split.val), set(split.test)]
    assert set().union(*parts) == set(NAMES) and sum(map(len, parts)) == len(NAMES)
    reordered = split_flights(list(reversed(NAMES)), seed=seed)  # the draw ignores input order
    assert set(reordered.test) == set(split.test) and set(reordered.val) == set(split.val)
    assert split_flights(NAMES, seed=seed) == split
    assert Split.from_dict(split.to_dict()) == split
    assert list(split.train) == sorted(split.train)  # parts keep the input order


def test_split_seeds_differ_and_small_datasets():
    assert split_flights(NAMES, seed=0).test != split_flights(NAMES, seed=1).test
    three = split_flights(["a", "b", "c"])
    assert (len(three.train), len(three.val), len(three.test)) == (1, 1, 1)
    two = split_flights(["a", "b"])
    assert (len(two.train), len(two.val), len(two.test)) == (1, 0, 1)
    with pytest.raises(DataError, match=r"test needs at least 2 flights \(groups\).*got 1: a$"):
        split_flights(["a"])
    assert split_flights(["a"], test_fraction=0.0, val_fraction=0.0).train == ("a",)


def test_split_explicit_names():
    split = split_flights(NAMES, test_names=["flight_18"], val_names=["flight_03", "flight_40"])
    assert split.test == ("flight_18",) and split.val == ("flight_03", "flight_40")
    assert "flight_18" not in split.train and len(split.train) == 51
    only_test = split_flights(NAMES, test_names=["flight_18"], seed=3)
    assert only_test.test == ("flight_18",) and len(only_test.val) == 5
    assert "flight_18" not in only_test.val
    with pytest.raises(DataError, match=r"unknown test flight\(s\) flight_99 \(available: flight_00, flight_01"):
        split_flights(NAMES, test_names=["flight_99"])
    with pytest.raises(DataError, match=r"in both test and val: flight_01"):
        split_flights(NAMES, test_names=["flight_01"], val_names=["flight_01"])
    with pytest.raises(DataError, match="more than once"):
        split_flights(["a", "a", "b"])
    with pytest.raises(DataError, match=r"no flights left for training: all 2 are held out, test a, val b$"):
        split_flights(["a", "b"], test_names=["a"], val_names=["b"])
    with pytest.raises(DataError, match=r"all 6 are held out, test a0, a1, a2, a3 and 1 more, val b$"):
        split_flights([f"a{k}" for k in range(5)] + ["b"], groups={f"a{k}": "a" for k in range(5)},
                      test_names=["a"], val_names=["b"])


def test_fit_normalization(flights, make_flight):
    stats = fit_normalization(flights)
    shapes = {k: v.shape for k, v in stats.items()}
    assert shapes == {
        "state_mean": (12,), "state_std": (12,), "command_mean": (4,), "command_std": (4,),
        "target_mean": (6,), "target_std": (6,),
    }
    assert all(v.dtype == np.float32 for v in stats.values())
    states = np.concatenate([f.states for f in flights])
    np.testing.assert_allclose(stats["state_mean"], states.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats["state_std"], states.std(0), rtol=1e-5)
    np.testing.assert_allclose(stats["target_mean"], stats["state_mean"][6:12])
    only_first = fit_normalization(flights[:1])
    assert not np.allclose(only_first["state_mean"], stats["state_mean"])  # uses only the flights given
    constant = make_flight(50, name="hover")
    constant = dataclasses.replace(constant, pos=np.full((50, 3), 2.0))
    constant_stats = fit_normalization([constant])
    np.testing.assert_array_equal(constant_stats["state_std"][3:6], 1.0)
    np.testing.assert_allclose(constant_stats["state_mean"][3:6], 2.0)
    with pytest.raises(DataError, match="no flights"):
        fit_normalization([])


def test_concatenate_keeps_every_window_and_its_flight(flights):
    from quadtcn.data import windowing

    spec = WindowSpec(8, 5)
    a, b = make_windows(flights[:1], spec), make_windows(flights[1:], spec)
    both = windowing.concatenate([a, b, b])
    assert len(both) == len(a) + 2 * len(b) and both.names == a.names + b.names + b.names
    idx = np.arange(len(both))
    joined = gather(both, idx)
    for key, value in gather(make_windows(list(flights) + list(flights[1:]), spec), idx).items():
        np.testing.assert_array_equal(joined[key], value)
    with pytest.raises(ConfigError, match="concatenate"):
        windowing.concatenate([a, make_windows(flights[:1], WindowSpec(9, 4))])
