"""Frame sources: bags (written here with rosbags), Velodyne / Ouster pcap, LAS, text."""

from __future__ import annotations

import numpy as np
import pytest

import pcground
from pcground import io, sim
from pcground.cli import main
from pcground.datasets import Dataset

from conftest import data_path

rosbags = pytest.importorskip("rosbags")
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from pcground.io.bags import (  # noqa: E402
    POINTCLOUD2,
    BagSource,
    array_to_pointcloud2,
    pointcloud2_to_array,
)

TS = get_typestore(Stores.ROS2_HUMBLE)


@pytest.fixture(scope="module")
def scans():
    out = []
    for seed in (1, 2, 3):
        cloud, ground = sim.scan(sim.scenes.suburban(seed=seed), sensor="VLP-16", seed=seed)
        out.append((cloud, ground))
    return out


def _header(k):
    Header = TS.types["std_msgs/msg/Header"]  # noqa: N806
    Time = TS.types["builtin_interfaces/msg/Time"]  # noqa: N806
    return Header(stamp=Time(sec=1000 + k, nanosec=5), frame_id="lidar")


LAYOUTS = {
    # name: (fields [(name, numpy type)], big endian, padding bytes after each point)
    "xyzi_f32": ([("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4")], False, 0),
    "ouster_like": ([("x", "f4"), ("y", "f4"), ("z", "f4"), ("_", "f4"), ("intensity", "f4"),
                     ("t", "u4"), ("reflectivity", "u2"), ("ring", "u2")], False, 6),
    "velodyne_be": ([("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4"),
                     ("ring", "u2"), ("time", "f4")], True, 2),
    "f64_ring_first": ([("ring", "u1"), ("x", "f8"), ("y", "f8"), ("z", "f8"),
                        ("remission", "u1")], False, 1),
}


def _message(cloud, layout, k):
    fields, big, pad = LAYOUTS[layout]
    order = ">" if big else "<"
    names, formats, offsets, off = [], [], [], 0
    for name, code in fields:
        names.append(name)
        formats.append(order + code)
        offsets.append(off)
        off += np.dtype(code).itemsize
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets,
                   "itemsize": off + pad})
    arr = np.zeros(len(cloud), dtype=dt)
    for j, c in enumerate("xyz"):
        arr[c] = cloud.xyz[:, j]
    for name, _ in fields:
        if name in ("intensity", "remission", "reflectivity"):
            scale = 1.0 if np.dtype(dt[name]).kind == "f" else 255.0
            arr[name] = cloud.intensity * scale
        elif name == "ring":
            arr[name] = 15 - cloud.ring  # ROS drivers count from the lowest beam
        elif name in ("t", "time"):
            arr[name] = np.arange(len(cloud)) % 1000
    PointField = TS.types["sensor_msgs/msg/PointField"]  # noqa: N806
    codes = {"i1": 1, "u1": 2, "i2": 3, "u2": 4, "i4": 5, "u4": 6, "f4": 7, "f8": 8}
    pfs = [PointField(name=n, offset=o, datatype=codes[c], count=1)
           for (n, c), o in zip(fields, offsets)]
    data = np.frombuffer(arr.tobytes(), np.uint8).copy()
    return TS.types[POINTCLOUD2](header=_header(k), height=1, width=len(cloud), fields=pfs,
                                 is_bigendian=big, point_step=dt.itemsize,
                                 row_step=dt.itemsize * len(cloud), data=data, is_dense=True)


def _write_bag(path, scans, layout, version=2, extra_topic=False):
    if version == 2:
        from pcground.io.bags import _rosbag2_writer

        writer = _rosbag2_writer(path)
    else:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    with writer:
        conn = writer.add_connection("/lidar/points", POINTCLOUD2, typestore=TS)
        other = writer.add_connection("/other/points", POINTCLOUD2, typestore=TS) \
            if extra_topic else None
        for k, (cloud, _) in enumerate(scans):
            raw = _message(cloud, layout, k)
            blob = TS.serialize_cdr(raw, POINTCLOUD2) if version == 2 else \
                TS.serialize_ros1(raw, POINTCLOUD2)
            writer.write(conn, 10**9 * (k + 1), blob)
            if other is not None:
                writer.write(other, 10**9 * (k + 1), blob)
    return path


@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_pointcloud2_layouts_round_trip(tmp_path, scans, layout):
    bag = _write_bag(tmp_path / "bag", scans, layout)
    src = BagSource(bag)
    assert len(src) == 3 and src.topic == "/lidar/points"
    ds = Dataset(bag)
    assert ds.layout == "bag" and len(ds) == 3
    assert [r.stem for r in ds.frames] == [f"lidar_points_{k:06d}" for k in range(3)]
    for k, _ref, cloud in ds.stream():
        want = scans[k][0]
        np.testing.assert_allclose(cloud.xyz, want.xyz, atol=1e-5)
        assert cloud.meta["stamp_ns"] == (1000 + k) * 10**9 + 5
        if cloud.intensity is not None:
            np.testing.assert_allclose(cloud.intensity, want.intensity, atol=1 / 255 + 1e-6)
        if cloud.ring is not None:
            np.testing.assert_array_equal(cloud.ring, 15 - want.ring)


def test_ros1_bag_and_topic_choice(tmp_path, scans):
    bag = _write_bag(tmp_path / "x.bag", scans[:2], "xyzi_f32", version=1, extra_topic=True)
    with pytest.raises(ValueError, match="several point-cloud topics.*--topic"):
        Dataset(bag)
    with pytest.raises(ValueError, match="is not a PointCloud2 or VelodyneScan topic"):
        Dataset(bag, topic="/nope")
    ds = Dataset(bag, topic="/other/points")
    assert len(ds) == 2 and ds.frames[0].topic == "/other/points"
    np.testing.assert_allclose(ds.read_cloud(1).xyz, scans[1][0].xyz, atol=1e-6)


def test_codec_padded_rows():
    arr = np.zeros(6, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    arr["x"] = np.arange(6)
    msg = array_to_pointcloud2(arr, _header(0), TS, height=2)
    assert (msg.height, msg.width, msg.point_step) == (2, 3, 12)
    # pad each row by 4 bytes
    data = np.asarray(msg.data).reshape(2, 36)
    padded = np.concatenate([data, np.zeros((2, 4), np.uint8)], axis=1).reshape(-1)
    msg2 = TS.types[POINTCLOUD2](header=msg.header, height=2, width=3, fields=msg.fields,
                                 is_bigendian=False, point_step=12, row_step=40, data=padded,
                                 is_dense=True)
    np.testing.assert_array_equal(pointcloud2_to_array(msg2)["x"], np.arange(6))
    bad = TS.types[POINTCLOUD2](header=msg.header, height=2, width=3, fields=msg.fields,
                                is_bigendian=False, point_step=12, row_step=40,
                                data=padded[:50], is_dense=True)
    with pytest.raises(ValueError, match="needs more than"):
        pointcloud2_to_array(bad)


def test_segment_a_bag_writes_a_split_bag(tmp_path, scans, capsys):
    bag = _write_bag(tmp_path / "rec", scans, "ouster_like")
    out = tmp_path / "out"
    assert main(["segment", str(bag), "-o", str(out), "-m", "height", "-p",
                 "sensor=VLP-16", "-q"]) == 0
    split = out / "rec_ground_split"
    assert "wrote" in capsys.readouterr().out and split.is_dir()
    g = BagSource(split, "/lidar/points/ground")
    n = BagSource(split, "/lidar/points/nonground")
    assert len(g) == len(n) == 3
    for k, cloud in g.iter_clouds():
        ref = pcground.segment_ground(scans[k][0], method="height", sensor="VLP-16")
        assert len(cloud) == ref.n_ground
        rest = n.read(k)
        assert len(cloud) + len(rest) == len(scans[k][0])
        assert set(cloud.meta["fields"]) >= {"x", "y", "z", "t", "ring", "reflectivity"}
    assert sorted(p.name for p in out.glob("*.npy")) == [f"lidar_points_{k:06d}.npy"
                                                         for k in range(3)]
    # never over an existing bag
    assert main(["segment", str(bag), "-o", str(out), "-m", "height", "-q"]) == 2
    assert "never overwritten" in capsys.readouterr().err


def test_segment_ground_takes_a_path(tmp_path, scans):
    cloud = scans[0][0]
    f = io.write_kitti_bin(tmp_path / "f.bin", cloud.to_numpy(("intensity",)))
    a = pcground.segment_ground(str(f), method="height")
    b = pcground.segment_ground(cloud.to_numpy(("intensity",)), method="height")
    np.testing.assert_array_equal(a.mask, b.mask)
    bag = _write_bag(tmp_path / "b", scans[:1], "xyzi_f32")
    with pytest.raises(ValueError, match="recording of many frames"):
        pcground.segment_ground(bag, method="height")


# --- pcap and other recordings (../shared/data/recordings) ------------------------------------

def test_velodyne_pcaps():
    pytest.importorskip("velodyne_decoder")
    for name, beams, n_full in (("velodyne_hdl32e_rlu_a.pcap", 32, 5),
                                ("velodyne_vlp16_rlu.pcap", 16, 1)):
        ds = Dataset(data_path("recordings", name))
        assert ds.layout == "velodyne_pcap" and len(ds) == n_full  # partial rotation dropped
        k, ref, cloud = next(ds.stream())
        assert cloud.meta["n_rings"] == beams and not cloud.meta["partial"]
        assert cloud.ring.max() == beams - 1 and cloud.time is not None
        el = np.degrees(np.arctan2(cloud.xyz[:, 2], np.hypot(cloud.xyz[:, 0], cloud.xyz[:, 1])))
        top, bottom = np.median(el[cloud.ring == 0]), np.median(el[cloud.ring == beams - 1])
        assert top > bottom  # ring 0 is the top beam
        res = pcground.segment_ground(cloud, method="height", sensor="VLP-16"
                                      if beams == 16 else "HDL-32E")
        assert 0 < res.n_ground < len(cloud)
    from pcground.io.sources import VelodynePcapSource

    every = VelodynePcapSource(data_path("recordings", "velodyne_hdl32e_rlu_a.pcap"),
                               include_partial=True)
    assert len(every) == 6 and every.frames[-1].partial


def test_ouster_pcaps():
    pytest.importorskip("ouster.sdk")
    for stem, beams in (("OS-1-128_v2.3.0_1024x10_lb_n3", 128), ("OS-0-32-U1_v2.2.0_1024x10", 32),
                        ("OS-1-32-G_v2.1.1_1024x10", 32)):
        ds = Dataset(data_path("recordings", "ouster", stem + ".pcap"))
        assert ds.layout == "ouster_pcap" and len(ds) >= 1
        _, _, cloud = next(ds.stream())
        assert cloud.meta["height"] == beams and cloud.meta["width"] == 1024
        assert len(cloud) == beams * 1024 and 0.3 < cloud.valid.mean() < 1.0
        assert cloud.ring.max() == beams - 1 and cloud.time is not None
        v = cloud.valid
        el = np.degrees(np.arctan2(cloud.xyz[v, 2], np.hypot(cloud.xyz[v, 0], cloud.xyz[v, 1])))
        r = cloud.ring[v]
        assert np.median(el[r == 0]) > np.median(el[r == beams - 1])


def test_ros2_bag_of_velodyne_packets(tmp_path):
    pytest.importorskip("velodyne_decoder")
    bag = data_path("recordings", "nebula_vlp32c")
    ds = Dataset(bag)
    assert ds.layout == "bag" and len(ds) == 5
    assert ds.source.msgtype == "velodyne_msgs/msg/VelodyneScan"
    clouds = [c for _, _, c in ds.stream()]
    assert all(not isinstance(c, Exception) for c in clouds)
    assert all(25_000 < len(c) < 28_000 for c in clouds)  # ~26.3k points a scan
    c = clouds[0]
    assert c.ring.max() == 31
    el = np.degrees(np.arctan2(c.xyz[:, 2], np.hypot(c.xyz[:, 0], c.xyz[:, 1])))
    assert np.median(el[c.ring == 0]) > np.median(el[c.ring == 31])
    out = tmp_path / "o"
    assert main(["segment", str(bag), "-o", str(out), "-m", "height", "-p", "sensor=VLP-32C",
                 "-q"]) == 0
    g = BagSource(out / "nebula_vlp32c_ground_split",
                  "/sensing/lidar/front/velodyne_packets/ground")
    assert len(g) == 5


def test_las_and_text(tmp_path):
    pytest.importorskip("laspy")
    for name in ("laspy_simple.las", "laspy_simple.laz", "laspy_test1_4.las"):
        c = io.read_cloud(data_path("recordings", "las", name))
        assert len(c) in (1065, 1000) and c.intensity is not None and c.time is not None
        assert 0 < c.intensity.max() <= 1
    (tmp_path / "a.xyz").write_text("# x y z i\n1 2 -1.7 30\n3 4 -1.7 200\n")
    (tmp_path / "calib.txt").write_text("P0: 7.1 0 6.0\nTr: 1 0 0\n")
    (tmp_path / "b.txt").write_text("X,Y,Z,reflectivity,laser_id\n1,2,-1.7,0.5,3\n")
    ds = Dataset(tmp_path)
    assert [r.path.name for r in ds.frames] == ["a.xyz", "b.txt"]  # calib.txt is no frame
    a, b = ds.read_cloud(0), ds.read_cloud(1)
    np.testing.assert_allclose(a.intensity, [30 / 255, 200 / 255], rtol=1e-6)
    assert b.ring.tolist() == [3] and b.intensity.tolist() == [0.5]


def test_ambiguous_bin_layouts(tmp_path, scans, capsys):
    cloud = scans[0][0]
    n = (len(cloud) // 12) * 12  # sizes that divide by 16 and 12 both
    m = (len(cloud) // 4) * 4
    x4 = io.write_kitti_bin(tmp_path / "four.bin", cloud.to_numpy(("intensity",))[:n])
    x3 = io.write_kitti_bin(tmp_path / "three.bin", cloud.xyz[:m])
    assert (tmp_path / "four.bin").stat().st_size % 48 == 0
    assert (tmp_path / "three.bin").stat().st_size % 48 == 0
    assert io.read_cloud(x4).intensity is not None and len(io.read_cloud(x4)) == n
    assert io.read_cloud(x3).intensity is None and len(io.read_cloud(x3)) == m
    odd = np.abs(cloud.xyz[:48]).astype(np.float32) * 0 + 1e3  # positive, not intensity-like
    io.write_kitti_bin(tmp_path / "odd.bin", odd)
    with pytest.raises(io.FormatError, match="--xyz-only"):
        io.read_cloud(tmp_path / "odd.bin")
    out = tmp_path / "o"
    assert main(["segment", str(x3), "-o", str(out), "-m", "height", "-q"]) == 0
    assert len(np.load(out / "three.npy")) == m


def test_ros2_bag_of_ouster_packets(tmp_path):
    pytest.importorskip("ouster.sdk")
    from ouster.sdk import core
    from ouster.sdk.pcap import PcapPacketSource

    from pcground.io.bags import _rosbag2_writer

    stem = data_path("recordings", "ouster", "OS-1-128_v2.3.0_1024x10_lb_n3.pcap")
    meta = stem.with_suffix(".json")
    from pcground.io.bags import _rosbags

    _, ts = _rosbags()  # the project's typestore, with the packet type registered
    packet_cls = ts.types["ouster_sensor_msgs/msg/PacketMsg"]
    string_cls = ts.types["std_msgs/msg/String"]
    bag = tmp_path / "ouster_bag"
    with _rosbag2_writer(bag) as w:
        c_meta = w.add_connection("/ouster/metadata", "std_msgs/msg/String", typestore=ts)
        c_pk = w.add_connection("/ouster/lidar_packets", "ouster_sensor_msgs/msg/PacketMsg",
                                typestore=ts)
        w.write(c_meta, 1, ts.serialize_cdr(string_cls(data=meta.read_text()),
                                            "std_msgs/msg/String"))
        for k, (_, pk) in enumerate(PcapPacketSource(str(stem), meta=[str(meta)])):
            if isinstance(pk, core.LidarPacket):
                msg = packet_cls(buf=np.frombuffer(bytes(pk.buf), np.uint8).copy())
                w.write(c_pk, 10 + k, ts.serialize_cdr(msg, "ouster_sensor_msgs/msg/PacketMsg"))
    ds = Dataset(bag)
    ref = Dataset(stem)
    assert len(ds) == len(ref) == 3
    for (_, _, a), (_, _, b) in zip(ds.stream(), ref.stream()):
        np.testing.assert_array_equal(a.xyz, b.xyz)
        np.testing.assert_array_equal(a.valid, b.valid)
        assert a.meta["height"] == 128
    out = tmp_path / "o"
    assert main(["segment", str(bag), "-o", str(out), "-m", "height", "-q"]) == 0
    assert len(BagSource(out / "ouster_bag_ground_split",
                         "/ouster/lidar_packets/ground")) == 3


def _write_mcap(path, scans, layout):
    """A ROS 2 MCAP file of PointCloud2 messages (the mcap package's writer)."""
    mcap_writer = pytest.importorskip("mcap.writer")
    msgdef = TS.generate_msgdef(POINTCLOUD2)
    msgdef = msgdef[0] if isinstance(msgdef, tuple) else msgdef
    with open(path, "wb") as f:
        w = mcap_writer.Writer(f)
        w.start(profile="ros2", library="pcground-test")
        sid = w.register_schema(name=POINTCLOUD2, encoding="ros2msg", data=msgdef.encode())
        cid = w.register_channel(topic="/lidar/points", message_encoding="cdr", schema_id=sid)
        for k, (cloud, _) in enumerate(scans):
            raw = bytes(TS.serialize_cdr(_message(cloud, layout, k), POINTCLOUD2))
            w.add_message(channel_id=cid, log_time=10**9 * (k + 1),
                          publish_time=10**9 * (k + 1), data=raw)
        w.finish()
    return path


def test_mcap_bare_and_in_a_ros2_bag_folder(tmp_path, scans):
    bare = _write_mcap(tmp_path / "drive.mcap", scans, "velodyne_be")
    ds = Dataset(bare)
    assert ds.layout == "bag" and len(ds) == 3
    np.testing.assert_allclose(ds.read_cloud(2).xyz, scans[2][0].xyz, atol=1e-5)
    folder = tmp_path / "bag"
    folder.mkdir()
    _write_mcap(folder / "bag_0.mcap", scans, "xyzi_f32")
    (folder / "metadata.yaml").write_text(
        "rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: mcap\n"
        "  duration:\n    nanoseconds: 2000000000\n  starting_time:\n"
        "    nanoseconds_since_epoch: 1000000000\n  message_count: 3\n"
        "  topics_with_message_count:\n    - topic_metadata:\n        name: /lidar/points\n"
        "        type: sensor_msgs/msg/PointCloud2\n        serialization_format: cdr\n"
        "        offered_qos_profiles: \"\"\n      message_count: 3\n"
        "  compression_format: \"\"\n  compression_mode: \"\"\n"
        "  relative_file_paths:\n    - bag_0.mcap\n  files:\n    - path: bag_0.mcap\n"
        "      starting_time:\n        nanoseconds_since_epoch: 1000000000\n"
        "      duration:\n        nanoseconds: 2000000000\n      message_count: 3\n")
    for path in (folder, folder / "bag_0.mcap"):
        ds = Dataset(path)
        assert len(ds) == 3
        np.testing.assert_allclose(ds.read_cloud(1).xyz, scans[1][0].xyz, atol=1e-6)


def test_show_a_frame_of_a_pcap(tmp_path, capsys):
    pytest.importorskip("velodyne_decoder")
    pytest.importorskip("matplotlib")
    pcap = data_path("recordings", "velodyne_vlp16_rlu.pcap")
    out = tmp_path / "f.png"
    assert main(["show", str(pcap), "--frame", "0", "-m", "height", "--sensor", "VLP-16",
                 "--no-3d", "-o", str(out)]) == 0
    assert out.stat().st_size > 10_000
    assert main(["show", str(pcap), "--frame", "9", "-m", "height", "--no-3d",
                 "-o", str(out)]) == 2
    assert "has 1 frame(s)" in capsys.readouterr().err


def test_label_a_bag_then_train_from_the_label_folder(tmp_path, scans):
    from pcground.cnn.train import load_frames

    bag = _write_bag(tmp_path / "rec", scans, "xyzi_f32")
    labels = tmp_path / "labels"
    assert main(["label", str(bag), "-o", str(labels), "--methods", "height,polar_grid",
                 "--sensor", "VLP-16", "-q"]) == 0
    ds = Dataset(labels)
    assert ds.layout == "labels" and len(ds.with_ground_truth()) == 3
    cloud, gt = ds[1]
    assert len(cloud) == len(scans[1][0]) and gt.shape == (len(cloud),)
    frames = load_frames([labels], sensor="VLP-16")
    assert len(frames) == 3 and frames[0].source == "heuristic"
    # lazily (a long recording: past IN_MEMORY_FRAMES) the bag's frames are read in one pass
    # and spilled to a temporary folder, read back when used, the same frames as in memory;
    # the folder goes with the last store that holds it
    import gc

    import torch  # noqa: F401 - train needs it; the suite runs with the test extra

    from pcground.cnn.train import FrameStore, TrainConfig, train

    store = load_frames([labels], sensor="VLP-16", lazy=True)
    assert isinstance(store, FrameStore) and store.names == [f.name for f in frames]
    (spill,) = store._spills
    assert spill.count == 3 and len(list(spill.path.glob("*.npz"))) == 3
    store.cache = 1
    for a, b in zip(frames, store):
        for x, y in ((a.cloud.xyz, b.cloud.xyz), (a.cloud.ring, b.cloud.ring),
                     (a.cloud.valid, b.cloud.valid), (a.cloud.intensity, b.cloud.intensity),
                     (a.labels, b.labels)):
            np.testing.assert_array_equal(x, y)
        assert b.source == "heuristic" and b.cloud.meta.get("ring_numbering") == \
            a.cloud.meta.get("ring_numbering")
    cfg = TrainConfig(model="L03+deconv-inc", sensor="VLP-16", pretrain_steps=4,
                      finetune_steps=0, eval_every=4, seed=2, threads=2, batch=2)
    train(cfg, tmp_path / "lazy", pretrain=store[1:] + frames[:1], progress=False)
    train(cfg, tmp_path / "eager", pretrain=frames[1:] + frames[:1], progress=False)
    a = torch.load(tmp_path / "lazy" / "weights.pt", weights_only=True)["state_dict"]
    b = torch.load(tmp_path / "eager" / "weights.pt", weights_only=True)["state_dict"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    folder = spill.path
    del store, spill
    gc.collect()
    assert not folder.exists()


# --- a folder of recordings ---------------------------------------------------------------------

def _recordings_folder(tmp_path, scans):
    """Two ROS 2 bags with the same topic, a ROS 1 bag and a frame file in one folder."""
    folder = tmp_path / "drive"
    folder.mkdir()
    _write_bag(folder / "morning", scans, "ouster_like")
    _write_bag(folder / "noon", scans[:2], "xyzi_f32")
    _write_bag(folder / "evening.bag", scans[2:], "velodyne_be", version=1)
    io.write_kitti_bin(folder / "single.bin", scans[0][0].to_numpy(("intensity",)))
    (folder / "notes").mkdir()  # a plain sub-folder: not a recording, not looked into
    return folder


def test_a_folder_of_bags_and_files(tmp_path, scans):
    folder = _recordings_folder(tmp_path, scans)
    ds = Dataset(folder)
    assert ds.layout == "folder" and len(ds) == 3 + 2 + 1 + 1
    assert set(ds.sources) == {folder / "morning", folder / "noon", folder / "evening.bag"}
    stems = [r.stem for r in ds.frames]
    assert len(set(stems)) == len(stems)  # the bags share a topic; their names keep them apart
    assert stems[:1] == ["evening_lidar_points_000000"]
    assert "morning_lidar_points_000002" in stems and "noon_lidar_points_000001" in stems
    assert "single" in stems
    assert ds.source_of(ds.by_stem()["single"]) is None
    # the stream reads each recording once and gives every frame, in the folder's order
    got = {}
    for k, ref, cloud in ds.stream():
        assert ref is ds.frames[k] and not isinstance(cloud, Exception)
        got[ref.stem] = cloud
    assert sorted(got) == sorted(stems)
    one = Dataset(folder / "morning")
    for _, ref, cloud in one.stream():
        np.testing.assert_array_equal(got["morning_" + ref.stem].xyz, cloud.xyz)
        np.testing.assert_array_equal(ds.read_cloud(stems.index("morning_" + ref.stem)).xyz,
                                      cloud.xyz)
    assert len(got["single"]) == len(scans[0][0])
    # a selection keeps the sources: frames of two recordings and the file, out of order
    sel = ds.select([ds.frames[4], ds.frames[0], ds.frames[-1]])
    assert [r.stem for _, r, _ in sel.stream()] == [r.stem for r in sel.frames]
    # the topic applies to the folder's bags; a folder without bags has no use for one
    assert len(Dataset(folder, topic="/lidar/points")) == len(ds)
    nope = Dataset(folder, topic="/nope")  # the bags without it are listed, the file read
    assert [r.stem for r in nope.frames] == ["single"]
    assert sorted(p.name for p, _ in nope.unopened) == ["evening.bag", "morning", "noon"]
    assert "topic '/nope' is not" in nope.unopened[0][1]
    plain = tmp_path / "plain"
    plain.mkdir()
    io.write_kitti_bin(plain / "a.bin", scans[0][0].to_numpy(("intensity",)))
    with pytest.raises(ValueError, match="applies to bags.*holds none"):
        Dataset(plain, topic="/lidar/points")


def test_an_unreadable_recording_in_a_folder_is_listed_and_the_rest_done(tmp_path, scans,
                                                                          capsys):
    pytest.importorskip("velodyne_decoder")
    folder = tmp_path / "f"
    folder.mkdir()
    io.write_kitti_bin(folder / "a.bin", scans[0][0].to_numpy(("intensity",)))
    (folder / "broken.pcap").write_bytes(b"\x00" * 100)
    ds = Dataset(folder)
    assert [r.stem for r in ds.frames] == ["a"]
    assert [p.name for p, _ in ds.unopened] == ["broken.pcap"]
    assert "not a readable Velodyne pcap" in ds.unopened[0][1]
    out = tmp_path / "out"
    assert main(["segment", str(folder), "-o", str(out), "-m", "height", "-q"]) == 1
    err = capsys.readouterr().err
    assert "1 frame(s) could not be processed" in err and "broken.pcap: recording not read" in err
    assert (out / "a.npy").is_file()
    assert main(["label", str(folder), "-o", str(tmp_path / "lab"), "--methods",
                 "height,polar_grid", "-q"]) == 1
    assert "broken.pcap: recording not read" in capsys.readouterr().err
    assert (tmp_path / "lab" / "a.npy").is_file()
    # nothing else in the folder: the reason is the error
    (folder / "a.bin").unlink()
    assert main(["segment", str(folder), "-o", str(tmp_path / "o2"), "-q"]) == 2
    assert "no point-cloud files" in (e := capsys.readouterr().err) and "broken.pcap" in e


def test_segment_a_folder_of_bags_splits_each_and_resumes(tmp_path, scans, capsys):
    folder = _recordings_folder(tmp_path, scans)
    out = tmp_path / "out"
    args = ["segment", str(folder), "-o", str(out), "-m", "height", "-p", "sensor=VLP-16",
            "-q"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert printed.count("wrote") == 3 and "segmented 7 frame(s)" in printed
    for name, n in (("morning", 3), ("noon", 2), ("evening", 1)):
        split = out / f"{name}_ground_split"
        g = BagSource(split, "/lidar/points/ground")
        assert len(g) == n
    assert len(list(out.glob("*.npy"))) == 7
    # an interrupted run: one split bag not written yet, one frame of its bag not finished
    import shutil

    shutil.rmtree(out / "morning_ground_split")
    (out / "morning_lidar_points_000001.npy").unlink()
    assert main(args + ["--resume"]) == 0
    printed = capsys.readouterr().out
    assert "segmented 1 frame(s)" in printed and "skipped 6 finished" in printed
    g = BagSource(out / "morning_ground_split", "/lidar/points/ground")
    n = BagSource(out / "morning_ground_split", "/lidar/points/nonground")
    assert len(g) == len(n) == 3  # every message, the two finished before taken from their .npy
    for k, cloud in g.iter_clouds():
        ref = pcground.segment_ground(scans[k][0], method="height", sensor="VLP-16")
        assert len(cloud) == ref.n_ground and len(cloud) + len(n.read(k)) == len(scans[k][0])


def test_label_a_folder_of_bags_and_files(tmp_path, scans):
    folder = _recordings_folder(tmp_path, scans)
    labels = tmp_path / "labels"
    assert main(["label", str(folder), "-o", str(labels), "--methods", "height,polar_grid",
                 "--sensor", "VLP-16", "--workers", "2", "-q"]) == 0
    ds = Dataset(labels)
    assert ds.layout == "labels" and len(ds.with_ground_truth()) == 7
    assert set(ds.sources) == {folder / "morning", folder / "noon", folder / "evening.bag"}
    cloud, gt = ds[ds.frames.index(ds.by_stem()["noon_lidar_points_000001"])]
    assert len(cloud) == len(scans[1][0]) and gt.shape == (len(cloud),) and (gt == 1).any()


def test_a_folder_of_ouster_pcaps():
    pytest.importorskip("ouster.sdk")
    ds = Dataset(data_path("recordings", "ouster"))
    assert ds.layout == "folder" and len(ds) == 5 and len(ds.sources) == 3
    assert [r.stem for r in ds.frames][:2] == ["OS-0-32-U1_v2.2.0_1024x10_000000",
                                               "OS-1-128_v2.3.0_1024x10_lb_n3_000000"]
    heights = [cloud.meta["height"] for _, _, cloud in ds.stream()]
    assert heights == [32, 128, 128, 128, 32]


def test_an_ouster_pcap_without_its_metadata_says_so(tmp_path):
    pytest.importorskip("velodyne_decoder")
    import shutil

    from pcground.io import FormatError

    src = data_path("recordings", "ouster", "OS-1-32-G_v2.1.1_1024x10.pcap")
    alone = shutil.copy(src, tmp_path / src.name)
    with pytest.raises(FormatError, match=r"no Velodyne packets.*OS-1-32-G_v2\.1\.1_1024x10\.json"):
        Dataset(alone)
