"""RealSense recordings as files, read without librealsense: is it one, is it complete, how many images.

librealsense writes a device's streams to a ROS bag: a ROS 2 rosbag2 SQLite file (``.db3``, what librealsense
2.58 and later write) or, up to 2.56, a ROS 1 bag (``.bag``, which librealsense still plays). Either
way every topic of the device starts with ``/device_0/`` (``/device_0/sensor_0/Depth_0/image/data``...), which
is what tells a RealSense recording from any other ROS bag.

Everything here reads a few kilobytes (the file's header, the topic table or the bag's index), so that a
source's ``claims`` stays cheap, and librealsense, which only says "malformed", is not the one to find out that
a file was cut short.
"""

from __future__ import annotations

import sqlite3
import struct
from pathlib import Path

from pow3rmap.errors import DatasetError

#: File name endings of RealSense recordings: rosbag2 SQLite (librealsense ≥ 2.57 writes it) and ROS 1 bag.
SUFFIXES = (".db3", ".bag")
#: What every topic of a RealSense recording starts with (one device per file).
DEVICE_TOPIC = "/device_0/"

_SQLITE_MAGIC = b"SQLite format 3\x00"
_ROS1_MAGIC = b"#ROSBAG V2.0\n"
# A recording's first topics come right after the file's header (ROS 1) or in the first SQLite pages (the
# topic table), so this much of the file is enough to see one.
_HEAD_BYTES = 1 << 20
# The bag header record's fields fit in its 4096-byte padded record.
_ROS1_HEADER_BYTES = 4096
_ROS1_OP_CONNECTION, _ROS1_OP_CHUNK_INFO, _ROS1_OP_BAG_HEADER = 0x07, 0x06, 0x03
# A bag's index is a few hundred bytes per topic and 8 per topic and chunk: far below this even for hours.
_ROS1_INDEX_MAX_BYTES = 64 << 20


def is_realsense_recording(path: str | Path) -> bool:
    """A ``.db3``/``.bag`` file that holds a RealSense device's topics; False for anything else, never raises.

    Looks at the file's magic bytes and for a ``/device_0/`` topic name in its first MiB (where a recording's
    first topics are) or, for a ROS 1 bag whose chunks are compressed, in its index.
    """
    path = Path(path)
    if path.suffix.lower() not in SUFFIXES:
        return False
    try:
        with path.open("rb") as file:
            head = file.read(_HEAD_BYTES)
    except OSError:  # a folder, no permission, gone: not ours to read
        return False
    ros1 = path.suffix.lower() == ".bag"
    if not head.startswith(_ROS1_MAGIC if ros1 else _SQLITE_MAGIC):
        return False
    if DEVICE_TOPIC.encode() in head:
        return True
    try:
        return ros1 and any(topic.startswith(DEVICE_TOPIC) for topic in _ros1_topic_counts(path))
    except (OSError, struct.error, KeyError):
        return False


def check_complete(path: Path) -> None:
    """Raise `DatasetError` naming ``path`` when the recording was cut short (a copy or a recording that stopped
    before the file was closed); librealsense would play such a file up to the cut, or refuse it as
    "malformed"."""
    size = path.stat().st_size
    with path.open("rb") as file:
        head = file.read(_ROS1_HEADER_BYTES + 64)
    if head.startswith(_SQLITE_MAGIC):
        expected = _sqlite_size(head)
        if expected is not None and size < expected:
            raise DatasetError(f"recording is truncated: {size} bytes where its SQLite header says {expected}; "
                               "record it again or copy the whole file", path=path)
    elif head.startswith(_ROS1_MAGIC):
        header = _ros1_bag_header(head)
        index_pos = header.get("index_pos", 0)
        if not 0 < index_pos < size:
            raise DatasetError(f"recording is truncated or was never closed: its index (at byte {index_pos}) is not "
                               f"inside the {size}-byte file; record it again, or `rosbag reindex` it", path=path)
        with path.open("rb") as file:
            file.seek(index_pos)
            records = sum(1 for _ in _ros1_records(file.read(_ROS1_INDEX_MAX_BYTES)))
        declared = header.get("conn_count", 0) + header.get("chunk_count", 0)
        if records < declared:
            raise DatasetError(f"recording is truncated or was never closed: its index holds {records} of the "
                               f"{declared} records its header declares; record it again, or `rosbag reindex` it",
                               path=path)
    else:
        raise DatasetError("not a RealSense recording: neither a rosbag2 SQLite (.db3) nor a ROS 1 bag (.bag) file",
                           path=path)


def image_counts(path: Path) -> tuple[int, int] | None:
    """(depth images, colour images) the recording holds, from its topic table (``.db3``) or index (``.bag``),
    without decoding any image; None when the file does not say."""
    try:
        topics = _db3_topic_counts(path) if path.suffix.lower() == ".db3" else _ros1_topic_counts(path)
    except (OSError, sqlite3.Error, struct.error, KeyError):
        return None  # only the progress bar needs it: librealsense reports a bad file when it opens it
    depth = sum(n for topic, n in topics.items() if _is_image_topic(topic, "Depth"))
    colour = sum(n for topic, n in topics.items() if _is_image_topic(topic, "Color"))
    return depth, colour


def _is_image_topic(topic: str, stream: str) -> bool:
    """``/device_0/sensor_N/<stream>_K/image/data[/compressed...]``: one message per image of the stream."""
    parts = topic.split("/")
    return (topic.startswith(DEVICE_TOPIC) and len(parts) >= 6 and parts[3].startswith(f"{stream}_")
            and parts[4:6] == ["image", "data"])


def _sqlite_size(head: bytes) -> int | None:
    """The database size in bytes its header gives (page size × page count), or None when the header's count is
    stale (written by an SQLite older than 3.7.0, when the two change counters differ)."""
    page_size, = struct.unpack(">H", head[16:18])
    page_size = 65536 if page_size == 1 else page_size  # 1 encodes 65536, which does not fit 16 bits
    change_counter, pages = struct.unpack(">II", head[24:32])
    valid_for, = struct.unpack(">I", head[92:96])
    return page_size * pages if pages and valid_for == change_counter else None


def _db3_topic_counts(path: Path) -> dict[str, int]:
    """{topic: messages} of a rosbag2 SQLite file. Reads each message row's topic id, not its image: SQLite keeps
    a large blob on overflow pages that this query never touches."""
    uri = f"{path.absolute().as_uri()}?mode=ro&immutable=1"  # no lock, no journal: another program may hold it
    connection = sqlite3.connect(uri, uri=True)
    try:
        rows = connection.execute(
            "SELECT topics.name, COUNT(*) FROM messages JOIN topics ON messages.topic_id = topics.id "
            "GROUP BY topics.name").fetchall()
    finally:
        connection.close()
    return {str(name): int(n) for name, n in rows}


def _ros1_records(data: bytes, offset: int = 0):
    """(header fields, data) of each ROS 1 bag record in ``data`` from ``offset``: a record is a uint32 header
    length, ``name=value`` fields each preceded by its uint32 length, a uint32 data length and the data. Stops
    before a record that ``data`` does not hold whole (a cut file)."""
    while offset + 4 <= len(data):
        header_len, = struct.unpack_from("<I", data, offset)
        header_end = offset + 4 + header_len
        if header_end + 4 > len(data):
            return
        data_len, = struct.unpack_from("<I", data, header_end)
        if header_end + 4 + data_len > len(data):
            return
        fields, at = {}, offset + 4
        while at + 4 <= header_end:
            field_len, = struct.unpack_from("<I", data, at)
            name, _, value = data[at + 4:min(at + 4 + field_len, header_end)].partition(b"=")
            fields[name.decode("ascii", "replace")] = value
            at += 4 + field_len
        yield fields, data[header_end + 4:header_end + 4 + data_len]
        offset = header_end + 4 + data_len


def _ros1_bag_header(head: bytes) -> dict[str, int]:
    """The bag header record's ``index_pos`` (where the index of connections and chunks starts), ``conn_count``
    and ``chunk_count`` (the records the index holds); {} when the file does not start with one."""
    for fields, _ in _ros1_records(head, len(_ROS1_MAGIC)):
        if fields.get("op") != bytes([_ROS1_OP_BAG_HEADER]):
            return {}
        layout = {"index_pos": "<Q", "conn_count": "<I", "chunk_count": "<I"}
        return {name: struct.unpack(code, fields[name])[0] for name, code in layout.items()
                if len(fields.get(name, b"")) == struct.calcsize(code)}
    return {}


def _ros1_topic_counts(path: Path) -> dict[str, int]:
    """{topic: messages} of a ROS 1 bag (0 for a topic without any), from the connection and chunk-info records
    of its index (at the end of the file, uncompressed whatever the chunks are); {} without an index."""
    with path.open("rb") as file:
        index_pos = _ros1_bag_header(file.read(_ROS1_HEADER_BYTES + 64)).get("index_pos")
        if not index_pos:
            return {}
        file.seek(index_pos)
        index = file.read(_ROS1_INDEX_MAX_BYTES)
    topics: dict[int, str] = {}
    counts: dict[str, int] = {}
    for fields, data in _ros1_records(index):
        op = fields.get("op")
        if op == bytes([_ROS1_OP_CONNECTION]):
            topic = fields["topic"].decode("utf-8", "replace")
            topics[struct.unpack("<I", fields["conn"])[0]] = topic
            counts.setdefault(topic, 0)
        elif op == bytes([_ROS1_OP_CHUNK_INFO]):
            for at in range(0, len(data) - 7, 8):
                connection, n = struct.unpack_from("<II", data, at)
                topic = topics.get(connection)
                if topic is not None:
                    counts[topic] = counts.get(topic, 0) + n
    return counts
