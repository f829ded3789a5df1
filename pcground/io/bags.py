"""ROS 1 / ROS 2 bags and MCAP through ``rosbags`` (``pip install 'pcground[ros]'``).

:class:`BagSource` lists the ``sensor_msgs/PointCloud2`` messages of a bag (one frame each,
any field layout: offsets, padding, ``row_step`` padding, big- and little-endian, counts > 1,
the usual intensity / ring / time aliases) and decodes them to :class:`~pcground.Cloud`s; a
topic of raw ``velodyne_msgs/VelodyneScan`` packets is decoded by velodyne-decoder (the
model from the packets' product id; the message definition is registered here, since bags
often lack it).
:func:`pointcloud2_to_array` and :func:`array_to_pointcloud2` are the codec;
:func:`write_split_bag` writes the ground / non-ground split of a run as a new ROS 2 bag.

A bag is a ROS 1 ``.bag`` file, a ROS 2 bag folder (``metadata.yaml`` + ``.db3`` / ``.mcap``)
or an ``.mcap`` / ``.db3`` file of such a folder.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import FormatError

__all__ = ["BagSource", "BagFrame", "is_bag", "pointcloud2_to_array", "array_to_pointcloud2",
           "write_split_bag", "POINTCLOUD2", "VELODYNE_SCAN"]

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
VELODYNE_SCAN = "velodyne_msgs/msg/VelodyneScan"
#: ouster-ros lidar packets (``uint8[] buf``), batched into scans with the sensor metadata.
OUSTER_PACKETS = ("ouster_sensor_msgs/msg/PacketMsg", "ouster_ros/msg/PacketMsg")
#: Message types a bag frame can come from.
FRAME_TYPES = (POINTCLOUD2, VELODYNE_SCAN, *OUSTER_PACKETS)
#: Message definitions bags often do not store.
_VELODYNE_MSGS = {
    "velodyne_msgs/msg/VelodynePacket": "builtin_interfaces/Time stamp\nuint8[1206] data\n",
    VELODYNE_SCAN: "std_msgs/Header header\nvelodyne_msgs/VelodynePacket[] packets\n",
    **{name: "uint8[] buf\n" for name in OUSTER_PACKETS},
}
#: Velodyne product id (byte 1205 of a data packet) -> velodyne-decoder model name.
_VELODYNE_PRODUCTS = {0x21: "HDL32E", 0x22: "VLP16", 0x23: "PuckLite", 0x24: "PuckHiRes",
                      0x28: "VLP32C", 0xA1: "VLS128"}
#: PointField datatype -> numpy type code.
_PF_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_NP_TO_PF = {v: k for k, v in _PF_TYPES.items()}


def _rosbags():
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    except ImportError:
        raise ValueError("reading ROS bags needs rosbags: pip install 'pcground[ros]'") from None
    ts = get_typestore(Stores.ROS2_HUMBLE)
    types: dict = {}
    for name, text in _VELODYNE_MSGS.items():
        types.update(get_types_from_msg(text, name))
    ts.register(types)
    return AnyReader, ts


def is_bag(path: str | os.PathLike) -> bool:
    """Whether ``path`` names a bag: a ``.bag`` / ``.mcap`` file, or a folder (or a ``.db3``
    inside one) with a ROS 2 ``metadata.yaml``."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file()
    name = p.name.lower()
    if name.endswith((".bag", ".mcap")):
        return True
    return name.endswith(".db3") and (p.parent / "metadata.yaml").is_file()


def _bag_paths(path: Path) -> list[Path]:
    # rosbags opens a ROS 2 bag by its folder, a ROS 1 bag by its file
    if path.is_file() and path.name.lower().endswith(".db3"):
        return [path.parent]
    if path.is_file() and path.name.lower().endswith(".mcap") and \
            (path.parent / "metadata.yaml").is_file():
        return [path.parent]
    return [path]


@dataclass(frozen=True)
class _McapConnection:
    topic: str
    msgtype: str
    channel_id: int


class _McapReader:
    """The part of rosbags' ``AnyReader`` that :class:`BagSource` uses, over a bare ``.mcap``
    file of CDR messages (``pip install mcap``; ROS 2 bag folders go through rosbags)."""

    def __init__(self, path: Path, typestore) -> None:
        try:
            from mcap.reader import make_reader
        except ImportError:
            raise ValueError(f"{path}: a bare .mcap file (no metadata.yaml) needs the mcap "
                             "package: pip install 'pcground[ros]'") from None
        self.path, self.typestore, self._make = path, typestore, make_reader

    def __enter__(self):
        self._f = open(self.path, "rb")
        summary = self._make(self._f).get_summary()
        if summary is None:
            raise FormatError(f"{self.path}: an MCAP file without a summary section")
        self.connections = [
            _McapConnection(ch.topic, summary.schemas[ch.schema_id].name, ch.id)
            for ch in summary.channels.values() if ch.schema_id in summary.schemas]
        return self

    def __exit__(self, *exc):
        self._f.close()

    def messages(self, connections=None):
        wanted = {c.channel_id: c for c in (connections or self.connections)}
        self._f.seek(0)
        for _, channel, message in self._make(self._f).iter_messages():
            conn = wanted.get(channel.id)
            if conn is not None:
                yield conn, int(message.log_time), message.data

    def deserialize(self, raw: bytes, msgtype: str):
        return self.typestore.deserialize_cdr(raw, msgtype)


def pointcloud2_to_array(msg) -> np.ndarray:
    """A ``sensor_msgs/PointCloud2`` message as a structured array (N = height x width), one
    field per PointField (count > 1 as a sub-array), in the message's byte order, copied out of
    the message buffer.

    Raises
    ------
    ValueError
        Fields that overlap or run past ``point_step``, unknown datatypes, a buffer shorter
        than ``row_step x height``.
    """
    h, w = int(msg.height), int(msg.width)
    step, row = int(msg.point_step), int(msg.row_step)
    n = h * w
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in msg.fields:
        code = _PF_TYPES.get(int(f.datatype))
        if code is None:
            raise ValueError(f"PointField {f.name!r} has unknown datatype {f.datatype}")
        count = max(1, int(f.count))
        size = np.dtype(code).itemsize * count
        if int(f.offset) + size > step:
            raise ValueError(f"PointField {f.name!r} (offset {f.offset}, {size} bytes) runs past "
                             f"point_step {step}")
        name = f.name or f"_unnamed{len(names)}"
        if name in names:
            name = f"{name}_{len(names)}"
        names.append(name)
        formats.append(order + code if count == 1 else (order + code, (count,)))
        offsets.append(int(f.offset))
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    data = np.asarray(msg.data, dtype=np.uint8)
    if n == 0:
        return np.zeros(0, dtype=dt)
    if row < w * step or data.size < row * (h - 1) + w * step:
        raise ValueError(f"PointCloud2 of {h} x {w} points, point_step {step}, row_step {row} "
                         f"needs more than its {data.size} bytes")
    if row != w * step:  # rows padded: drop the padding
        data = np.lib.stride_tricks.as_strided(data, shape=(h, w * step), strides=(row, 1))
    buf = np.ascontiguousarray(data).reshape(-1)[: n * step]
    return np.frombuffer(buf.tobytes(), dtype=dt, count=n)


def array_to_pointcloud2(points: np.ndarray, header, typestore, *, height: int = 1):
    """A structured array (scalar numeric fields) as a ``sensor_msgs/PointCloud2`` message,
    packed little-endian without padding."""
    PointCloud2 = typestore.types[POINTCLOUD2]  # noqa: N806 - the message class
    PointField = typestore.types["sensor_msgs/msg/PointField"]  # noqa: N806
    fields, offset, packed = [], 0, []
    for name in points.dtype.names:
        base = points.dtype[name].base
        code = base.str.lstrip("<>|=")
        if code not in _NP_TO_PF:
            raise ValueError(f"field {name!r} of dtype {base} has no PointField datatype")
        count = int(np.prod(points.dtype[name].shape)) if points.dtype[name].shape else 1
        fields.append(PointField(name=name, offset=offset, datatype=_NP_TO_PF[code],
                                 count=count))
        packed.append((name, "<" + code, points.dtype[name].shape))
        offset += np.dtype(code).itemsize * count
    arr = points.astype(np.dtype(packed)) if len(points) else np.zeros(0, np.dtype(packed))
    n = len(arr)
    width = n // height if height else n
    data = np.frombuffer(arr.tobytes(), dtype=np.uint8).copy()
    return PointCloud2(header=header, height=height if n else 1, width=width if n else 0,
                       fields=fields, is_bigendian=False, point_step=offset,
                       row_step=offset * (width if n else 0), data=data, is_dense=False)


@dataclass(frozen=True)
class BagFrame:
    """One PointCloud2 message of a bag: its position, topic and header time (ns)."""

    index: int
    topic: str
    stamp_ns: int
    log_time_ns: int


class BagSource:
    """The PointCloud2 messages of a bag as frames.

    Parameters
    ----------
    path : path-like
        A bag (see :func:`is_bag`).
    topic : str, optional
        The PointCloud2 topic to read; required when the bag has several.

    Raises
    ------
    ValueError
        rosbags missing, no PointCloud2 topic, several without ``topic``, an unknown topic.
    """

    def __init__(self, path: str | os.PathLike, topic: str | None = None) -> None:
        self.path = Path(path)
        any_reader, self.typestore = _rosbags()
        self._reader_cls = any_reader
        try:
            with self._open() as reader:
                self.all_topics = {c.topic: c.msgtype for c in reader.connections}
                clouds = sorted(t for t, m in self.all_topics.items() if m in FRAME_TYPES)
                if topic is None:
                    if not clouds:
                        raise ValueError(f"{self.path}: no {POINTCLOUD2} or {VELODYNE_SCAN} "
                                         f"topic (topics: {_describe(self.all_topics)})")
                    if len(clouds) > 1:
                        raise ValueError(f"{self.path} has several point-cloud topics "
                                         f"({', '.join(clouds)}): pick one with topic= / "
                                         "--topic")
                    topic = clouds[0]
                elif topic not in clouds:
                    raise ValueError(f"{self.path}: topic {topic!r} is not a PointCloud2 or "
                                     f"VelodyneScan topic (topics: "
                                     f"{_describe(self.all_topics)})")
                self.topic = topic
                self.msgtype = self.all_topics[topic]
                conns = [c for c in reader.connections if c.topic == topic]
                if self.msgtype in OUSTER_PACKETS:
                    self._ouster_info = self._ouster_metadata(reader)
                    self.frames = [BagFrame(i, topic, stamp, t)
                                   for i, (stamp, t, _) in enumerate(self._ouster_scans(reader))]
                else:
                    self.frames: list[BagFrame] = [
                        BagFrame(i, topic, 0, int(t))
                        for i, (_, t, _) in enumerate(reader.messages(connections=conns))]
        except ValueError:
            raise
        except Exception as err:  # rosbags raises its own types for unreadable bags
            raise FormatError(f"{self.path}: not a readable bag: {type(err).__name__}: "
                              f"{err}") from None

    def _open(self):
        paths = _bag_paths(self.path)
        if paths[0].is_file() and paths[0].name.lower().endswith(".mcap"):
            return _McapReader(paths[0], self.typestore)  # a bare MCAP file, no metadata.yaml
        return self._reader_cls(paths, default_typestore=self.typestore)

    def __len__(self) -> int:
        return len(self.frames)

    def stem(self, frame: BagFrame) -> str:
        """Output name of a frame: the topic's name characters and the message index."""
        return f"{re.sub(r'[^A-Za-z0-9]+', '_', frame.topic).strip('_')}_{frame.index:06d}"

    def iter_clouds(self, indices: Sequence[int] | None = None) -> Iterator[tuple[int, object]]:
        """(index, Cloud or the error decoding it) for the messages (all, or ``indices``), in
        bag order, reading the bag once."""
        from ..cloud import as_cloud

        want = None if indices is None else set(int(i) for i in indices)
        if self.msgtype in OUSTER_PACKETS:
            yield from self._iter_ouster(want)
            return
        with self._open() as reader:
            conns = [c for c in reader.connections if c.topic == self.topic]
            for i, (conn, t, raw) in enumerate(reader.messages(connections=conns)):
                if want is not None and i not in want:
                    continue
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                    arr, header, extra = self._decode(msg)
                    stamp = int(header.stamp.sec) * 10**9 + int(header.stamp.nanosec)
                    meta = {"topic": self.topic, "index": i, "stamp_ns": stamp,
                            "log_time_ns": int(t), "frame_id": header.frame_id,
                            "fields": list(arr.dtype.names), "msgtype": self.msgtype, **extra}
                    yield i, as_cloud(arr, meta=meta)
                except Exception as err:  # one bad message: report it, go on
                    yield i, ValueError(f"{self.path} message {i} on {self.topic}: "
                                        f"{type(err).__name__}: {err}")

    def read(self, index: int):
        """The cloud of message ``index`` (reads the bag up to it)."""
        for _, got in self.iter_clouds([index]):
            if isinstance(got, Exception):
                raise got
            return got
        raise IndexError(f"{self.path}: no message {index} on {self.topic}")

    def _decode(self, msg):
        """(structured points, header, extra meta) of one message."""
        if self.msgtype == POINTCLOUD2:
            arr = pointcloud2_to_array(msg)
            extra = {"width": int(msg.width), "height": int(msg.height)} \
                if int(msg.height) > 1 else {}
            return arr, msg.header, extra
        return _decode_velodyne_scan(msg) + ({"ring_numbering": "top_down"},)

    # --- ouster-ros packet topics ---------------------------------------------------------------
    def _ouster_metadata(self, reader):
        """The sensor info: a ``std_msgs/String`` topic named ``.../metadata`` in the bag, or a
        ``<bag>.json`` / ``metadata.json`` beside it."""
        try:
            from ouster.sdk import core
        except ImportError:
            raise ValueError("decoding Ouster packets needs ouster-sdk: "
                             "pip install 'pcground[ouster]'") from None
        text = None
        meta_conns = [c for c in reader.connections if c.msgtype == "std_msgs/msg/String"
                      and c.topic.rstrip("/").endswith("metadata")]
        for conn, _, raw in reader.messages(connections=meta_conns):
            text = reader.deserialize(raw, conn.msgtype).data
            break
        if text is None:
            for cand in (self.path.with_suffix(".json"), self.path / "metadata.json",
                         self.path.parent / "metadata.json"):
                if cand.is_file():
                    text = cand.read_text()
                    break
        if text is None:
            raise ValueError(f"{self.path}: Ouster packets need the sensor metadata: a "
                             "std_msgs/String '.../metadata' topic or a .json beside the bag")
        try:
            return core.SensorInfo(text)
        except Exception as err:  # the sdk's own parse errors
            raise FormatError(f"{self.path}: unreadable Ouster metadata: {err}") from None

    def _ouster_scans(self, reader):
        """(stamp_ns, log_time_ns of the scan's last packet, scan) of every complete scan."""
        import warnings

        from ouster.sdk import core

        info = self._ouster_info
        conns = [c for c in reader.connections if c.topic == self.topic]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            batcher = core.FrameBatcher(info)
            frame = core.LidarFrame(info)
            last_t = 0
            for conn, t, raw in reader.messages(connections=conns):
                buf = np.asarray(reader.deserialize(raw, conn.msgtype).buf, dtype=np.uint8)
                packet = core.LidarPacket(int(buf.size))
                np.asarray(packet.buf)[:] = buf
                if batcher(packet, frame):
                    if frame.complete():
                        yield int(frame.timestamp[0]), int(last_t), frame
                    frame = core.LidarFrame(info)
                last_t = t
            if frame.complete():
                yield int(frame.timestamp[0]), int(last_t), frame

    def _iter_ouster(self, want):
        from ouster.sdk import core

        from ..cloud import as_cloud
        from .ouster import ouster_cloud

        lut = core.XYZLut(self._ouster_info)
        with self._open() as reader:
            for i, (_, t, scan) in enumerate(self._ouster_scans(reader)):
                if want is not None and i not in want:
                    continue
                try:
                    cloud = ouster_cloud(scan, self._ouster_info, lut, i, "bag")
                    yield i, as_cloud(cloud, meta={"topic": self.topic, "log_time_ns": t,
                                                   "msgtype": self.msgtype})
                except Exception as err:
                    yield i, ValueError(f"{self.path} scan {i} on {self.topic}: {err}")

    def arrays(self):
        """(index, structured points, header) of the topic's frames, in order (for writing
        outputs)."""
        if self.msgtype in OUSTER_PACKETS:
            yield from self._ouster_arrays()
            return
        with self._open() as reader:
            conns = [c for c in reader.connections if c.topic == self.topic]
            for i, (conn, _, raw) in enumerate(reader.messages(connections=conns)):
                arr, header, _ = self._decode(reader.deserialize(raw, conn.msgtype))
                yield i, arr, header


    def _ouster_arrays(self):
        header_cls = self.typestore.types["std_msgs/msg/Header"]
        time_cls = self.typestore.types["builtin_interfaces/msg/Time"]
        for i, cloud in self._iter_ouster(None):
            if isinstance(cloud, Exception):
                raise cloud
            arr = np.zeros(len(cloud), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                              ("intensity", "<f4"), ("ring", "<u2"),
                                              ("t", "<f8")])
            for j, f in enumerate("xyz"):
                arr[f] = cloud.xyz[:, j]
            arr["intensity"], arr["ring"], arr["t"] = cloud.intensity, cloud.ring, cloud.time
            stamp = int(cloud.meta["stamp_ns"])
            header = header_cls(stamp=time_cls(sec=stamp // 10**9, nanosec=stamp % 10**9),
                                frame_id="os_sensor")
            yield i, arr, header


def _decode_velodyne_scan(msg):
    """A ``velodyne_msgs/VelodyneScan`` (raw packets) decoded by velodyne-decoder, the model
    from the packets' product id; rings numbered top beam = 0."""
    try:
        import velodyne_decoder as vd
    except ImportError:
        raise ValueError("decoding VelodyneScan packets needs velodyne-decoder: "
                         "pip install 'pcground[velodyne]'") from None
    if not msg.packets:
        raise ValueError("VelodyneScan message without packets")
    product = int(np.asarray(msg.packets[0].data)[1205])
    model = _VELODYNE_PRODUCTS.get(product)
    if model is None:
        raise ValueError(f"unknown Velodyne product id 0x{product:02x} in the packets")
    packets = vd.PacketVector()
    for p in msg.packets:
        packets.append(vd.VelodynePacket(int(p.stamp.sec) + int(p.stamp.nanosec) * 1e-9,
                                         np.asarray(p.data, dtype=np.uint8).tolist()))
    _, pts = vd.ScanDecoder(vd.Config(model=getattr(vd.Model, model))).decode(packets)
    ring = pts[:, 6].astype(np.int64)
    n_rings = int(ring.max()) + 1 if ring.size else 0
    arr = np.zeros(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                    ("intensity", "<f4"), ("ring", "<u2"), ("time", "<f4")])
    for j, f in enumerate("xyz"):
        arr[f] = pts[:, j]
    arr["intensity"] = pts[:, 3]
    arr["ring"] = n_rings - 1 - ring  # the decoder counts from the lowest beam
    arr["time"] = pts[:, 4]
    return arr, msg.header


def _rosbag2_writer(path: Path):
    """A rosbags ROS 2 writer (newer rosbags need the bag version, 0.9 take none)."""
    from rosbags.rosbag2 import Writer

    try:
        return Writer(path, version=8)
    except TypeError:
        return Writer(path)


def _describe(topics: dict) -> str:
    return ", ".join(f"{t} [{m}]" for t, m in sorted(topics.items())) or "none"


def write_split_bag(out: str | os.PathLike, source: BagSource, masks: dict[int, np.ndarray],
                    ) -> Path:
    """Write a ROS 2 bag at ``out`` with, for each message that has a mask, its points split
    into ``<topic>/ground`` and ``<topic>/nonground`` PointCloud2 messages (same fields,
    header and log time). The bag is written into a temporary folder and renamed into place.

    Raises
    ------
    ValueError
        ``out`` exists already (bags are never overwritten) or is the input bag.
    """
    import shutil
    import tempfile

    out = Path(out)
    if out.exists():
        raise ValueError(f"{out} exists: a bag is never overwritten; choose another output")
    if out.resolve() == source.path.resolve():
        raise ValueError(f"{out} is the input bag")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    tmp.rmdir()  # rosbags creates the bag folder itself
    try:
        ts = source.typestore
        with _rosbag2_writer(tmp) as writer:
            conn_g = writer.add_connection(source.topic.rstrip("/") + "/ground", POINTCLOUD2,
                                           typestore=ts)
            conn_n = writer.add_connection(source.topic.rstrip("/") + "/nonground",
                                           POINTCLOUD2, typestore=ts)
            frames = {f.index: f for f in source.frames}
            for i, arr, header in source.arrays():
                if i not in masks:
                    continue
                m = np.asarray(masks[i], dtype=bool)
                if m.shape != (len(arr),):
                    raise ValueError(f"mask of message {i} has {m.shape}, cloud {len(arr)}")
                t = frames[i].log_time_ns
                for conn, sel in ((conn_g, m), (conn_n, ~m)):
                    part = array_to_pointcloud2(arr[sel], header, ts)
                    writer.write(conn, t, ts.serialize_cdr(part, POINTCLOUD2))
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
