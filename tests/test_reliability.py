"""The red-team defects (docs/reliability.md): each test failed before its fix."""

from __future__ import annotations

import json
import os
import socket
import stat
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest

import pcground
from pcground import io, limits, sim
from pcground.cli import main
from pcground.rings import estimate_rings

from conftest import data_path


@pytest.fixture(scope="module")
def frame():
    cloud, ground = sim.scan(sim.scenes.suburban(seed=21), seed=21)
    return cloud.to_numpy(("intensity",)), ground


# --- 1, 12: outputs never overwrite each other or an input; folder runs finish the rest ------

def test_frames_sharing_a_stem_are_refused_before_any_work(tmp_path, frame, capsys):
    pts, _ = frame
    d = tmp_path / "in"
    io.write_kitti_bin(d / "frame.bin", pts)
    io.write_cloud(d / "frame.pcd", pts)
    io.write_cloud(d / "frame.ply", pts)
    out = tmp_path / "out"
    assert main(["segment", str(d), "-o", str(out), "-m", "height", "-q"]) == 2
    assert "would both write" in capsys.readouterr().err
    assert not list(out.glob("*.npy")) if out.exists() else True
    assert main(["label", str(d), "-o", str(tmp_path / "lab"), "--methods", "height",
                 "-q"]) == 1
    assert "would both write" in capsys.readouterr().err
    assert not list((tmp_path / "lab").glob("*.npy"))


def test_output_folder_equal_to_input_folder_is_refused(tmp_path, frame, capsys):
    pts, _ = frame
    io.write_kitti_bin(tmp_path / "a.bin", pts)
    assert main(["segment", str(tmp_path), "-o", str(tmp_path), "-m", "height", "-q"]) == 2
    assert "is the input folder" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin"]


def test_a_corrupt_frame_does_not_stop_the_run(tmp_path, frame, capsys):
    pts, _ = frame
    d = tmp_path / "in"
    io.write_kitti_bin(d / "a.bin", pts)
    (d / "b.bin").write_bytes(b"\x00" * 13)  # not a whole number of records
    io.write_kitti_bin(d / "c.bin", pts)
    out = tmp_path / "out"
    assert main(["segment", str(d), "-o", str(out), "-m", "height", "-q"]) == 1
    err = capsys.readouterr().err
    assert "1 frame(s) could not be processed" in err and "b.bin" in err and "13 bytes" in err
    assert sorted(p.name for p in out.glob("*.npy")) == ["a.npy", "c.npy"]
    lab = tmp_path / "lab"
    assert main(["label", str(d), "-o", str(lab), "--methods", "height", "-q",
                 "--workers", "2"]) == 1
    assert "b.bin" in capsys.readouterr().err
    assert sorted(p.name for p in lab.glob("*.npy")) == ["a.npy", "c.npy"]


def test_read_cloud_names_folders_and_fifos(tmp_path):
    with pytest.raises(IsADirectoryError, match="is a folder, not a point-cloud file"):
        io.read_cloud(tmp_path)
    fifo = tmp_path / "x.bin"
    os.mkfifo(fifo)
    with pytest.raises(ValueError, match="not a regular file"):
        io.read_cloud(fifo)


# --- 10: file modes and stale temporary files --------------------------------------------------

def test_outputs_get_the_umask_mode_and_keep_an_existing_mode(tmp_path):
    old = os.umask(0o022)
    try:
        p = io.atomic_write_text(tmp_path / "a.txt", "x")
        assert stat.S_IMODE(p.stat().st_mode) == 0o644
        os.chmod(p, 0o640)
        io.atomic_write_text(p, "y")
        assert stat.S_IMODE(p.stat().st_mode) == 0o640 and p.read_text() == "y"
    finally:
        os.umask(old)


def test_resume_removes_stale_temporary_files(tmp_path, frame):
    pts, _ = frame
    io.write_kitti_bin(tmp_path / "in" / "a.bin", pts)
    out = tmp_path / "out"
    assert main(["segment", str(tmp_path / "in"), "-o", str(out), "-m", "height", "-q"]) == 0
    stale = out / ".a.npy.q1w2e3.tmp"
    stale.write_bytes(b"partial")
    assert main(["segment", str(tmp_path / "in"), "-o", str(out), "-m", "height", "-q",
                 "--resume"]) == 0
    assert not stale.exists()


# --- 3: intensity -------------------------------------------------------------------------------

def test_non_finite_intensity_makes_only_that_point_invalid():
    pts = io.read_kitti_bin(data_path("semantickitti", "seq00_000000.bin"))
    seg = pcground.make_segmenter("cnn", model="L03+deconv-inc", precision="fp32")
    bad = pts.copy()
    bad[1000, 3] = np.nan
    bad[2000, 3] = np.inf
    res = seg.segment(bad)
    assert not res.valid[[1000, 2000]].any() and not res.mask[[1000, 2000]].any()
    keep = np.ones(len(pts), bool)
    keep[[1000, 2000]] = False
    ref = seg.segment(pts[keep])
    np.testing.assert_array_equal(res.mask[keep], ref.mask)


def test_intensity_scale_does_not_change_the_mask():
    pts = io.read_kitti_bin(data_path("semantickitti", "seq00_000000.bin"))
    seg = pcground.make_segmenter("cnn", model="L03+deconv-inc", precision="fp32")
    a = seg.segment(pts)
    scaled = pts.copy()
    scaled[:, 3] *= 255.0
    b = seg.segment(scaled)
    assert a.mask.mean() > 0.3
    assert np.mean(a.mask == b.mask) > 0.999


# --- 4: one stray point -------------------------------------------------------------------------

def test_one_stray_point_keeps_scan_order_rings():
    pts = io.read_kitti_bin(data_path("semantickitti", "seq00_000000.bin"))
    ref = estimate_rings(pts)
    for stray in ([8.0, 1.0, -1.7, 0.3], [-12.0, -3.0, 0.5, 0.1]):
        more = np.vstack([pts, np.float32(stray)])
        got = estimate_rings(more)
        np.testing.assert_array_equal(got[:-1], ref)
        assert got.max() <= 63


# --- 5: allocations bounded by the input ------------------------------------------------------

def test_huge_ring_ids_are_refused_quickly():
    pts = np.c_[np.random.default_rng(0).normal(size=(100, 3)) * 10, np.zeros(100),
                np.full(100, 65535)].astype(np.float32)
    t = time.perf_counter()
    with pytest.raises(ValueError, match="MAX_RINGS"):
        pcground.segment_ground(pts, method="ring_breakpoint")
    assert time.perf_counter() - t < 5


def test_grid_and_weights_caps(tmp_path):
    with pytest.raises(ValueError, match="MAX_GRID_CELLS"):
        pcground.make_segmenter("mrf", max_range=1e6, r_step=0.01)
    with pytest.raises(ValueError, match="MAX_GRID_CELLS"):
        pcground.make_segmenter("polar_grid", max_range=1e5, r_step=0.01)
    torch = pytest.importorskip("torch")
    from pcground.cnn.weights_io import load_weights, shipped_weights

    blob = torch.load(shipped_weights("L03+deconv-inc"), weights_only=True)
    for key, value, msg in (("n_rings", 20000, "n_rings"), ("threshold", 7.0, "threshold"),
                            ("columns", 2_000_000, "columns"), ("in_channels", -1, "in_ch")):
        bad = {**blob, "meta": {**blob["meta"], key: value}}
        p = tmp_path / f"{key}.pt"
        torch.save(bad, p)
        with pytest.raises(ValueError, match=msg):
            load_weights(p)


def test_lzf_pcd_that_would_decode_past_the_cap(tmp_path, monkeypatch):
    pts = np.zeros(200_000, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    pts["x"] = 1.0
    p = tmp_path / "z.pcd"
    io.write_pcd(p, pts, data="binary_compressed")
    assert p.stat().st_size < 100_000  # compresses ~30x
    monkeypatch.setattr(limits, "MAX_DECODED_BYTES", 1_000_000)
    with pytest.raises(io.FormatError, match="MAX_DECODED_BYTES"):
        io.read_cloud(p)


def test_npy_header_claiming_more_than_the_file(tmp_path):
    p = tmp_path / "big.npy"
    header = np.lib.format.header_data_from_array_1_0(np.zeros((1, 4), np.float32))
    header["shape"] = (10**12, 4)
    with open(p, "wb") as f:
        np.lib.format.write_array_header_1_0(f, header)
        f.write(b"\x00" * 64)
    with pytest.raises(io.FormatError, match="claims .* bytes of data"):
        io.read_cloud(p)


# --- 7: readers name the file -----------------------------------------------------------------

def _pcd(tmp_path, header: str, body: bytes = b"") -> os.PathLike:
    p = tmp_path / "h.pcd"
    p.write_bytes(header.encode() + body)
    return p


PCD_HEAD = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"


@pytest.mark.parametrize("header, match", [
    (PCD_HEAD + "WIDTH\nHEIGHT 1\nPOINTS 1\nDATA ascii\n1 2 3\n", "WIDTH needs one value"),
    (PCD_HEAD + "WIDTH -1\nHEIGHT 1\nPOINTS -1\nDATA ascii\n", "must be >= 0"),
    (PCD_HEAD + "WIDTH x\nHEIGHT 1\nPOINTS 1\nDATA ascii\n1 2 3\n", "not an integer"),
    ("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 q\nTYPE F F F\nWIDTH 1\nPOINTS 1\nDATA ascii\n1 2 3\n",
     "not an integer"),
    ("FIELDS x y z i\nSIZE 4 4 4 1\nTYPE F F F U\nWIDTH 2\nPOINTS 2\nDATA ascii\n"
     "1 2 3 300\n1 2 3 -5\n", "not whole numbers in \\[0, 255\\]"),
    (PCD_HEAD + "WIDTH 1\nPOINTS 1\nVIEWPOINT a b\nDATA ascii\n1 2 3\n", "VIEWPOINT"),
    (PCD_HEAD + "WIDTH 1\nPOINTS 1\nDATA ascii\n1 2 zz\n", "not a number"),
])
def test_malformed_pcd_headers(tmp_path, header, match):
    p = _pcd(tmp_path, header)
    with pytest.raises(io.FormatError, match=match) as err:
        io.read_cloud(p)
    assert str(p) in str(err.value)


@pytest.mark.parametrize("header, match", [
    ("ply\nformat\nelement vertex 1\nproperty float x\nend_header\n", "incomplete"),
    ("ply\nformat ascii 1.0\nelement vertex -1\nproperty float x\nproperty float y\n"
     "property float z\nend_header\n", "negative"),
    ("ply\nformat ascii 1.0\nelement vertex\nend_header\n", "incomplete"),
    ("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
     "property float z\nproperty uchar intensity\nend_header\n1 2 3 300\n1 2 3 -5\n",
     "not whole numbers"),
    ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float\nend_header\n", "incomplete"),
])
def test_malformed_ply_headers(tmp_path, header, match):
    p = tmp_path / "h.ply"
    p.write_bytes(header.encode())
    with pytest.raises(io.FormatError, match=match) as err:
        io.read_cloud(p)
    assert str(p) in str(err.value)


# --- 9: messages instead of tracebacks ----------------------------------------------------------

def test_cli_messages_not_tracebacks(tmp_path, frame, capsys):
    pts, _ = frame
    f = tmp_path / "a.bin"
    io.write_kitti_bin(f, pts)
    assert main(["annotate", str(f), "-o", str(tmp_path / "l.npy"), "--port", "99999"]) == 2
    assert "--port 99999" in capsys.readouterr().err
    pred, gt = tmp_path / "pred", tmp_path / "gt"
    pred.mkdir()
    gt.mkdir()
    np.save(pred / "a.npy", np.zeros(3, dtype=[("a", "<f4")]))
    io.write_label(gt / "a.label", np.zeros(3, np.uint32))
    assert main(["eval", str(pred), str(gt)]) == 2
    assert "a.npy" in capsys.readouterr().err


def test_train_resume_with_a_corrupt_checkpoint(tmp_path, capsys):
    pytest.importorskip("torch")
    data = tmp_path / "sim"
    sim.write_dataset(data, 1, scene="flat", seed=3)
    out = tmp_path / "run"
    out.mkdir()
    (out / "checkpoint.pt").write_bytes(b"garbage")
    frame_file = str(next(data.glob("*.bin")))
    assert main(["train", "--model", "L03+deconv-inc", "--finetune", frame_file,
                 "--finetune-steps", "2", "--eval-every", "1", "-o", str(out), "--resume",
                 "-q"]) == 2
    err = capsys.readouterr().err
    assert "checkpoint.pt" in err and "not a usable checkpoint" in err


# --- 11: ransac is reproducible ---------------------------------------------------------------

def test_ransac_is_reproducible_on_degenerate_input_under_threads():
    rng = np.random.default_rng(4)
    pts = np.c_[rng.uniform(-5, 5, (54, 2)), np.full(54, -1.7)].astype(np.float32)
    pts[:20, 2] += rng.normal(0, 0.3, 20).astype(np.float32)
    seg = pcground.make_segmenter("ransac")
    ref = seg.segment(pts).mask
    results = []

    def work():
        s = pcground.make_segmenter("ransac")
        for _ in range(50):
            results.append(s.segment(pts).mask)

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 200 and all(np.array_equal(m, ref) for m in results)


# --- 6: the annotation server -------------------------------------------------------------------

@pytest.fixture
def server(tmp_path, frame):
    from pcground.annotate_server import AnnotationSession, make_server

    pts, _ = frame
    f = tmp_path / "a.bin"
    io.write_kitti_bin(f, pts)
    srv = make_server(AnnotationSession(f, tmp_path / "labels.npy"))
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    try:
        yield srv
    finally:
        srv.shutdown()
        srv.server_close()


def _raw(srv, request: bytes, timeout=5.0) -> tuple[int, dict]:
    with socket.create_connection(("127.0.0.1", srv.server_address[1]), timeout=timeout) as s:
        s.sendall(request)
        data = b""
        while True:
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    status = int(head.split(b" ", 2)[1])
    return status, (json.loads(body) if body.startswith(b"{") else {})


def _post(srv, path, body: bytes, *, host=None, ctype="application/json", origin=None,
          token=True, length=None):
    port = srv.server_address[1]
    lines = [f"POST {path} HTTP/1.1", f"Host: {host or f'127.0.0.1:{port}'}",
             f"Content-Type: {ctype}", f"Content-Length: {len(body) if length is None else length}",
             "Connection: close"]
    if origin:
        lines.append(f"Origin: {origin}")
    if token:
        lines.append(f"X-Pcground-Token: {srv.token}")
    return _raw(srv, ("\r\n".join(lines) + "\r\n\r\n").encode() + body)


def test_server_accepts_the_page_and_refuses_cross_site(server):
    port = server.server_address[1]
    ok, _ = _post(server, "/api/flood", b'{"seeds": [5], "mode": "add"}',
                  origin=f"http://127.0.0.1:{port}")
    assert ok == 200
    assert _post(server, "/api/save", b"{}", origin="http://evil.example")[0] == 403
    assert _post(server, "/api/save", b"{}", ctype="text/plain")[0] == 415
    assert _post(server, "/api/save", b"{}", token=False)[0] == 403
    status, body = _raw(server, b"GET /api/points HTTP/1.1\r\nHost: attacker.example\r\n"
                                b"Connection: close\r\n\r\n")
    assert status == 403 and "Host" in body["error"]
    page = urllib.request.urlopen(f"http://127.0.0.1:{port}/").read().decode()
    assert server.token in page and len(server.token) >= 24


@pytest.mark.parametrize("body, length, status", [
    (b"{}", -1, 400),
    (b'{"seeds": [1180591620717411303424]}', None, 400),
    (b'{"seeds": [1e30]}', None, 400),
    (b'{"seeds": [true]}', None, 400),
    (b"[" * 100000 + b"]" * 100000, None, 400),
    (b'{"seeds": [1], "t1": "x"}', None, 400),
    (b'{"seeds": [1], "mode": "delete"}', None, 400),
    (b"{not json", None, 400),
])
def test_server_bad_requests_get_json_errors(server, body, length, status):
    got, err = _post(server, "/api/flood", body, length=length)
    assert got == status and "error" in err


def test_server_short_body_times_out_without_blocking_others(server, monkeypatch):
    port = server.server_address[1]
    slow = socket.create_connection(("127.0.0.1", port))
    slow.sendall(f"POST /api/save HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: "
                 f"application/json\r\nX-Pcground-Token: {server.token}\r\n"
                 "Content-Length: 100\r\n\r\n{}".encode())
    t = time.perf_counter()
    meta = json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/api/meta", timeout=5))
    assert meta["n"] > 0 and time.perf_counter() - t < 3
    slow.close()
    status, body = _raw(server, b"BREW / HTTP/1.0\r\nHost: x\r\n\r\n")
    assert status == 501 and "error" in body
