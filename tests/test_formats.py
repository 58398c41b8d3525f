"""formats: detection, stream maps, and logs of every format through load_flights and the CLI
(the tests write their own logs: write_ulog, write_dataflash, write_rosbag, write_crazyflie)."""

import dataclasses

import pytest

import write_crazyflie
import write_dataflash
import write_rosbag
import write_ulog
from logflight import log_flight
from quadtcn import cli
from quadtcn.data import formats, readers
from quadtcn.errors import ConfigError
from quadtcn.data.formats import streammap


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """A folder with one log of each format, 6 s each, written from the same kind of flight."""
    folder = tmp_path_factory.mktemp("logs")
    flights = [log_flight(seconds=6.0, seed=i, name=f"f{i}") for i in range(4)]
    write_ulog.write_ulog(flights[0], folder / "px4.ulg")
    write_dataflash.write_bin(flights[1], folder / "ardupilot.bin")
    write_crazyflie.write_log(folder / "log00", flights[2])
    bag = write_rosbag.write_bag(flights[3], folder / "bag", storage="mcap")
    topics = folder.parent / "topics.toml"
    topics.write_text('format = "rosbag"\n' + write_rosbag.stream_map_toml(clock="log"))
    return folder, bag, topics


def test_stream_maps_know_every_format():
    assert tuple(formats.FORMATS) == streammap.FORMAT_NAMES


def test_detect_names_each_format_by_suffix_and_first_bytes(logs):
    folder, bag, _ = logs
    assert {p.name: formats.detect(p) for p in folder.iterdir()} == {
        "px4.ulg": "ulog", "ardupilot.bin": "dataflash", "log00": "crazyflie", "bag": "rosbag"}
    (folder.parent / "notes.bin").write_bytes(b"hello")
    assert formats.detect(folder.parent / "notes.bin") is None


def test_a_folder_of_logs_of_every_format_loads_at_one_rate(logs):
    folder, _, topics = logs
    result = readers.load_flights(folder, rate_hz=100.0, topics=topics)
    assert sorted(result.origin.values()) == ["ardupilot", "bag", "log00", "px4"]
    assert result.dt == pytest.approx(0.01) and all(len(f) > 400 for f in result.flights)
    # one dataset, one rate: without --rate the Crazyflie's 101 Hz is not the others' 100 Hz
    with pytest.raises(readers.DataError, match=r"one dataset must have one sample rate"):
        readers.load_flights(folder, topics=topics)


def test_inspect_lists_each_logs_streams_and_channels(logs, capsys):
    folder, _, topics = logs
    assert cli.main(["inspect", str(folder), "--rate", "100", "--topics", str(topics)]) == 0
    out = capsys.readouterr().out
    assert "px4.ulg (ulog):" in out and "log00 (crazyflie):" in out and "bag (rosbag):" in out
    assert "body_rate <- vehicle_angular_velocity" in out and "commands  <- RCOU C1 C2 C3 C4" in out
    assert "4 flights at 100 Hz" in out


def test_a_bad_log_is_one_line_and_exit_2(logs, tmp_path, capsys):
    folder, _, _ = logs
    # a bag without a stream map: no topics to read
    assert cli.main(["inspect", str(folder / "bag")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--topics" in err
    # a Crazyflie log cut off at its end (logging stopped mid-write) is a normal log: read, with a note
    data = (folder / "log00").read_bytes()
    (tmp_path / "log01").write_bytes(data[: len(data) * 2 // 3])
    assert cli.main(["inspect", str(tmp_path / "log01")]) == 0
    assert "logging stopped mid-write" in capsys.readouterr().out
    # damage inside (a byte flipped into an unknown event id): one line naming the file and the byte
    corrupt = bytearray(data)
    start = write_crazyflie.write_log(tmp_path / "log02", log_flight(seconds=6.0, seed=2, name="f2")).starts[40]
    corrupt[start] ^= 0xFF
    (tmp_path / "log02").write_bytes(bytes(corrupt))
    assert cli.main(["inspect", str(tmp_path / "log02")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"log02: corrupted at byte {start}" in err and "--skip-bad" in err  # the flag to try
    assert cli.main(["inspect", str(tmp_path / "log02"), "--skip-bad"]) == 0
    assert "unknown event id" in capsys.readouterr().out


def test_stream_map_files_override_a_formats_defaults(tmp_path):
    path = tmp_path / "map.toml"
    path.write_text('[streams]\ncommands = "actuator_motors"\n[commands]\nmotors = [1, 0, 3, 2]\n')
    base = streammap.StreamMap("base", {"attitude": "a", "commands": "c"}, world="ned")
    got = streammap.read_stream_map(path, base)
    assert got.streams == {"attitude": "a", "commands": "actuator_motors"} and got.motors == (1, 0, 3, 2)
    assert dataclasses.replace(got, streams=base.streams, motors=base.motors, name="base") == base
    assert streammap.applies(got, "ulog") and streammap.applies(path, "rosbag")  # no format: every one
    path.write_text('format = ["rosbag"]\n')
    assert streammap.applies(path, "rosbag") and not streammap.applies(path, "ulog")


@pytest.mark.parametrize("text, message", [
    ("[stream]\n", r"unknown section \[stream\]"),
    ("[streams]\nattitude = 3\n", r"\[streams\] attitude must be a topic"),
    ("[frames]\nworld = 'nwu'\n", r"\[frames\] world must be one of enu, ned"),
    ("[commands]\nmotors = [0, 0, 1, 2]\n", r"motors must be 4 different output indices"),
    ("[commands]\nrange = [1, 0]\n", r"range must be \[low, high\]"),
    ("[time]\nmax_gap_factor = 1\n", r"max_gap_factor must be a number > 1"),
    ("[time]\nclok = 'log'\n", r"unknown key 'clok' in \[time\]"),
    ("format = 'px5'\n", r"format must be one or a list of ulog, dataflash"),
])
def test_a_bad_stream_map_is_one_line(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message) as error:
        streammap.read_stream_map(path, streammap.StreamMap("base", {}))
    assert str(error.value).startswith(str(path)) and "\n" not in str(error.value)


def test_a_missing_library_names_its_extra(tmp_path):
    with pytest.raises(readers.DataError, match=r"x.ulg: reading this format needs no_such_module_q: "
                                                 r"pip install 'quadtcn\[ulog\]'"):
        formats.require("no_such_module_q.sub", "ulog", tmp_path / "x.ulg")
