"""Reading what can be read of a ROS 2 bag cut short (a recording killed, a disk full): the whole
messages of its MCAP and sqlite3 storage files before where each stops. rosbags refuses such a
file outright; ``rosbag.read`` comes here with ``skip_bad``. A ROS 1 bag cut short has no index
and is not read (``rosbag reindex`` rebuilds one).
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Callable

from ...errors import DataError


def salvage(path: Path, why: str, wanted: set) -> tuple[list, Callable, float, str]:
    """The whole messages of a bag's storage files (MCAP, sqlite3) before where each is cut short:
    (connections with their message counts, ``messages(connections)`` yielding (connection, log ns,
    raw), the span in s, a note). ``why``: the error that opening the bag gave."""
    files = sorted(path.glob("*.mcap")) + sorted(path.glob("*.db3")) if path.is_dir() else [path]
    connections, records = [], []
    for file in files:
        found, read = (_salvage_mcap if file.suffix.lower() == ".mcap" else _salvage_sqlite)(file, wanted)
        connections += found
        records += sorted(read, key=lambda r: r[1])
    if not records:
        raise DataError(f"{path}: cannot open the bag ({why}) and no whole message could be read from it")
    counts = {id(c): 0 for c in connections}
    for connection, _, _ in records:
        counts[id(connection)] += 1
    span_s = (records[-1][1] - records[0][1]) * 1e-9

    def messages(wanted):
        topics = {c.topic for c in wanted}
        return (r for r in records if r[0].topic in topics)

    note = f"{path}: cut short or damaged ({why}); read the {len(records)} whole messages before it ({span_s:.3f} s)"
    return [c._replace(msgcount=counts[id(c)]) for c in connections], messages, span_s, note


def _connection(cid: int, topic: str, msgtype: str, encoding: str = "", text: str = ""):
    """A rosbags ``Connection`` of a salvaged storage file (``encoding``: ros2msg, ros2idl or none)."""
    from rosbags.interfaces import Connection, ConnectionExtRosbag2, MessageDefinition
    from rosbags.interfaces import MessageDefinitionFormat as Format

    fmt = {"ros2msg": Format.MSG, "ros2idl": Format.IDL}.get(encoding, Format.NONE)
    return Connection(cid, topic, msgtype, MessageDefinition(fmt, text if fmt != Format.NONE else ""), "", 0,
                      ConnectionExtRosbag2("cdr", []), None)


def _salvage_mcap(path: Path, wanted: set):
    """(connections, [(connection, log ns, raw or None)]) from an MCAP file's whole records, up to the
    first one cut short or damaged; raw only for the ``wanted`` topics."""
    import mmap

    schemas, channels, records = {}, {}, []
    with open(path, "rb") as handle:
        try:
            with mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ) as data:
                for op, body in _mcap_records(data, 8, len(data)):  # 8: after the magic
                    if op == 0x03:  # schema: id, name, encoding, definition
                        name, at = _string(body, 2)
                        encoding, at = _string(body, at)
                        schemas[struct.unpack_from("<H", body)[0]] = (name, encoding, _string(body, at)[0])
                    elif op == 0x04:  # channel: id, schema id, topic, ...
                        cid, sid = struct.unpack_from("<HH", body)
                        channels[cid] = _connection(cid, _string(body, 4)[0], *schemas.get(sid, ("",)))
                    elif op == 0x05 and (c := channels.get(struct.unpack_from("<H", body)[0])):  # channel, seq, log
                        records.append((c, struct.unpack_from("<Q", body, 6)[0],
                                        bytes(body[22:]) if c.topic in wanted else None))
        except Exception:  # an empty file, garbage past the cut (struct, unicode, zstd errors): stop there
            pass
    return list(channels.values()), records


def _mcap_records(data, start: int, end: int):
    """(opcode, body) of each whole record in ``data[start:end]``, chunks opened (one cut short too,
    if uncompressed: its whole records); stops at a record cut short."""
    from rosbags.rosbag2.storage_mcap import decompress

    while start + 9 <= end:
        op, size = data[start], struct.unpack_from("<Q", data, start + 1)[0]
        body, whole, start = data[start + 9:min(start + 9 + size, end)], start + 9 + size <= end, start + 9 + size
        if op != 0x06 or len(body) < 40:
            if whole:
                yield op, body
                continue
            return
        usize, crc = struct.unpack_from("<QI", body, 16)  # chunk: times, sizes, crc, compression, records
        compression, at = _string(body, 28)
        records = body[at + 8:at + 8 + struct.unpack_from("<Q", body, at)[0]]
        if not whole and compression:
            return
        inner = decompress(records, compression, usize, crc) if whole else records
        yield from _mcap_records(inner, 0, len(inner))
        if not whole:
            return


def _string(body, at: int) -> tuple[str, int]:
    """An MCAP string (uint32 length, UTF-8) at ``at``, and the offset after it."""
    size = struct.unpack_from("<I", body, at)[0]
    return bytes(body[at + 4:at + 4 + size]).decode(), at + 4 + size


def _salvage_sqlite(path: Path, wanted: set):
    """(connections, [(connection, log ns, raw or None)]) of a sqlite3 file cut short: a copy whose
    header claims only the whole pages left, read row by row up to the first page missing; raw only
    for the ``wanted`` topics."""
    import shutil
    import sqlite3
    import tempfile

    connections, records = {}, []
    with tempfile.TemporaryDirectory() as folder:
        copy = Path(folder, path.name)
        shutil.copyfile(path, copy)
        with open(copy, "r+b") as handle:
            page = int.from_bytes(handle.read(18)[16:], "big")
            page = 65536 if page == 1 else page
            pages = copy.stat().st_size // page if page else 0
            handle.truncate(pages * page)
            handle.seek(28)  # the header's page count: SQLite takes one larger than the file as damage
            handle.write(struct.pack(">I", pages))
        db = sqlite3.connect(f"file:{copy}?mode=ro", uri=True)
        try:
            kinds = {}  # type -> (encoding, definition), in bags since ROS 2 Iron
            if db.execute("SELECT name FROM sqlite_master WHERE name = 'message_definitions'").fetchone():
                query = "SELECT topic_type, encoding, encoded_message_definition FROM message_definitions"
                kinds = {t: (e, d) for t, e, d in db.execute(query)}
            for cid, topic, msgtype in db.execute("SELECT id, name, type FROM topics"):
                connections[cid] = _connection(cid, topic, msgtype, *kinds.get(msgtype, ()))
            for cid, log_ns, raw in db.execute("SELECT topic_id, timestamp, data FROM messages"):
                if cid in connections and isinstance(log_ns, int) and isinstance(raw, bytes):  # else a damaged row
                    records.append((connections[cid], log_ns, raw if connections[cid].topic in wanted else None))
        except sqlite3.DatabaseError:
            pass  # the first page missing: what came before it is read
        finally:
            db.close()
    return list(connections.values()), records
