import numpy as np
import pytest

from pcground import io
from pcground.io import FormatError

from conftest import data_path


def _structured(n=500, seed=0):
    rng = np.random.default_rng(seed)
    a = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "u1"),
                           ("ring", "<u2"), ("timestamp", "<f8")])
    a["x"], a["y"], a["z"] = rng.normal(0, 10, (3, n)).astype(np.float32)
    a["intensity"] = rng.integers(0, 256, n)
    a["ring"] = rng.integers(0, 128, n)
    a["timestamp"] = rng.uniform(0, 0.1, n)
    return a


def test_kitti_bin_roundtrip_and_sizes(tmp_path):
    pts = np.random.default_rng(0).normal(size=(100, 4)).astype(np.float32)
    p = io.write_kitti_bin(tmp_path / "a.bin", pts)
    np.testing.assert_array_equal(io.read_kitti_bin(p), pts)
    (tmp_path / "t.bin").write_bytes(pts.tobytes()[:-6])
    with pytest.raises(FormatError, match=r"t\.bin: 1594 bytes .* 16 bytes"):
        io.read_kitti_bin(tmp_path / "t.bin")
    (tmp_path / "x.bin").write_bytes(pts[:, :3].copy().tobytes()[:12 * 33])
    with pytest.raises(FormatError, match="xyz_only=True"):
        io.read_kitti_bin(tmp_path / "x.bin")
    assert io.read_kitti_bin(tmp_path / "x.bin", xyz_only=True).shape == (33, 3)


def test_label_and_ann(tmp_path):
    lab = (np.arange(10, dtype=np.uint32) << 16) | 40
    io.write_label(tmp_path / "a.label", lab)
    np.testing.assert_array_equal(io.read_label(tmp_path / "a.label", 10) & io.SEMANTIC_MASK, 40)
    with pytest.raises(FormatError, match="expected 11"):
        io.read_label(tmp_path / "a.label", 11)
    g = np.random.default_rng(1).random(130) < 0.5
    io.write_ann(tmp_path / "a.bin.ann", g)
    lines = (tmp_path / "a.bin.ann").read_text().split()
    assert len(lines) == 128
    full = io.read_ann(tmp_path / "a.bin.ann", n_points=130)
    np.testing.assert_array_equal(full[:128], g[:128].astype(np.int8))
    assert (full[128:] == -1).all()
    with pytest.raises(FormatError, match="expected 64"):
        io.read_ann(tmp_path / "a.bin.ann", n_points=200)
    (tmp_path / "b.bin.ann").write_text("0\n2\n")
    with pytest.raises(FormatError, match="0 or 1"):
        io.read_ann(tmp_path / "b.bin.ann")


@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
def test_pcd_roundtrip(tmp_path, data):
    a = _structured()
    io.write_pcd(tmp_path / "a.pcd", a, data=data, width=50, height=10)
    b, meta = io.read_pcd(tmp_path / "a.pcd")
    assert meta["width"] == 50 and meta["height"] == 10 and meta["data"] == data
    for f in a.dtype.names:
        assert b[f].dtype == a[f].dtype
        np.testing.assert_array_equal(b[f], a[f])


def test_pcd_matches_open3d(tmp_path):
    o3d = pytest.importorskip("open3d")
    a = _structured(2000)
    io.write_pcd(tmp_path / "c.pcd", a, data="binary_compressed")
    t = o3d.t.io.read_point_cloud(str(tmp_path / "c.pcd"))
    np.testing.assert_array_equal(t.point.positions.numpy(), np.c_[a["x"], a["y"], a["z"]])
    np.testing.assert_array_equal(t.point.ring.numpy().ravel(), a["ring"])


def test_pcd_truncated(tmp_path):
    a = _structured(100)
    for data in ("binary", "binary_compressed"):
        p = io.write_pcd(tmp_path / f"{data}.pcd", a, data=data)
        raw = p.read_bytes()
        (tmp_path / "cut.pcd").write_bytes(raw[:-40])
        with pytest.raises(FormatError, match="truncated|corrupt"):
            io.read_pcd(tmp_path / "cut.pcd")
    (tmp_path / "h.pcd").write_bytes(b"VERSION 0.7\nFIELDS x y z\n")
    with pytest.raises(FormatError, match="DATA"):
        io.read_pcd(tmp_path / "h.pcd")


@pytest.mark.parametrize("binary", [True, False])
def test_ply_roundtrip(tmp_path, binary):
    from numpy.lib import recfunctions

    a = recfunctions.repack_fields(_structured(300)[["x", "y", "z", "intensity", "ring"]])
    io.write_ply(tmp_path / "a.ply", a, binary=binary)
    b = io.read_ply(tmp_path / "a.ply")
    for f in a.dtype.names:
        np.testing.assert_array_equal(b[f], a[f])
    c = io.read_cloud(tmp_path / "a.ply")
    np.testing.assert_array_equal(c.ring, a["ring"])
    if binary:
        raw = (tmp_path / "a.ply").read_bytes()
        (tmp_path / "t.ply").write_bytes(raw[:-10])
        with pytest.raises(FormatError, match="truncated"):
            io.read_ply(tmp_path / "t.ply")


def test_write_cloud_all_formats(tmp_path, small_cloud):
    from pcground import as_cloud

    c = as_cloud(small_cloud, ring=np.arange(len(small_cloud)) % 64)
    for ext in (".bin", ".pcd", ".ply", ".npy"):
        p = io.write_cloud(tmp_path / f"c{ext}", c)
        back = io.read_cloud(p)
        np.testing.assert_array_equal(back.xyz, c.xyz)
        np.testing.assert_allclose(back.intensity, c.intensity)
        if ext != ".bin":
            np.testing.assert_array_equal(back.ring, c.ring)


def test_atomic_and_protect(tmp_path):
    src = tmp_path / "in.bin"
    io.write_kitti_bin(src, np.ones((2, 4), np.float32))
    with pytest.raises(ValueError, match="refusing to overwrite"):
        io.write_kitti_bin(src, np.zeros((2, 4), np.float32), protect=(src,))
    np.testing.assert_array_equal(io.read_kitti_bin(src), 1)
    with pytest.raises(RuntimeError):
        with io.atomic_open(tmp_path / "partial.bin") as f:
            f.write(b"123")
            raise RuntimeError("boom")
    assert not (tmp_path / "partial.bin").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_find_frames_and_format(tmp_path):
    for n in ("b.bin", "a.pcd", "c.label", "d.bin.ann", "e.pcd.bin", ".hidden.bin"):
        (tmp_path / n).write_bytes(b"")
    assert [p.name for p in io.find_frames(tmp_path)] == ["a.pcd", "b.bin", "e.pcd.bin"]
    assert io.cloud_format("x.pcd.bin") == "nuscenes"
    with pytest.raises(ValueError, match="unknown point-cloud file type"):
        io.cloud_format("x.e57")
    with pytest.raises(FileNotFoundError):
        io.read_cloud(tmp_path / "missing.bin")


def test_npy_errors(tmp_path):
    np.save(tmp_path / "bad.npy", np.zeros((4, 7)))
    with pytest.raises(FormatError, match="shape"):
        io.read_npy(tmp_path / "bad.npy")


@pytest.mark.parametrize("rel,n_min", [
    ("semantickitti/seq00_000000.bin", 120000), ("kitti_unlabeled/raw_pcd/0000000000.pcd", 100000),
    ("other_sensors/os128_000000.pcd", 240000), ("other_sensors/nuscenes_hdl32e.pcd.bin", 30000),
    ("other_sensors/rellis_vlp32_000104.bin", 30000), ("other_sensors/argoverse2_xyz.npy", 90000),
])
def test_real_files(rel, n_min):
    c = io.read_cloud(data_path(rel))
    assert len(c) >= n_min
    if c.intensity is not None:
        assert 0 <= np.nanmin(c.intensity) and np.nanmax(c.intensity) <= 1


def test_real_labels_and_os128_types():
    p = data_path("semantickitti/seq00_000000.bin")
    c = io.read_cloud(p)
    lab = io.read_label(p.with_suffix(".label"), len(c))
    assert set(np.unique(lab & 0xFFFF)) & {40, 48, 72}
    pts, meta = io.read_pcd(data_path("other_sensors/os128_000000.pcd"))
    assert meta["data"] == "binary_compressed"
    assert pts["ring"].dtype == np.uint16 and pts["timestamp"].dtype == np.float64
    assert pts["intensity"].dtype == np.uint8
