"""Datasets: layouts, ground-truth pairing, output planning and the resume rule."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pcground import io, sim
from pcground.datasets import Dataset, Outputs, find_gt, gt_files


def _frame(seed: int = 0, n_keep: int | None = None):
    cloud, _ = sim.scan(sim.scenes.flat(seed=seed), sensor="VLP-16", seed=seed)
    pts = cloud.to_numpy(("intensity",))
    lab = sim.to_semantickitti(cloud.attrs["semantic"])
    return pts[:n_keep], lab[:n_keep]


@pytest.fixture(scope="module")
def frame():
    return _frame(0, 3000)


def test_flat_folder_pairs_each_kind_of_ground_truth(tmp_path, frame):
    pts, lab = frame
    io.write_kitti_bin(tmp_path / "a.bin", pts)
    io.write_label(tmp_path / "a.label", lab)
    io.write_kitti_bin(tmp_path / "b.bin", pts)
    io.write_ann(tmp_path / "b.bin.ann", lab < 50)
    io.write_cloud(tmp_path / "c.ply", pts)
    io.write_labels(tmp_path / "c.gt.npy", np.ones(len(pts), np.int8))
    io.write_kitti_bin(tmp_path / "d.bin", pts)  # no ground truth
    ds = Dataset(tmp_path)
    assert ds.layout == "folder"
    assert [r.stem for r in ds.frames] == ["a", "b", "c", "d"]  # .gt.npy is not a frame
    assert [r.gt_path.name if r.gt_path else None for r in ds.frames] == \
        ["a.label", "b.bin.ann", "c.gt.npy", None]
    assert len(ds.with_ground_truth()) == 3
    cloud, gt = ds[0]
    assert len(cloud) == len(pts) and gt.dtype == np.int8 and set(np.unique(gt)) <= {-1, 0, 1}
    assert (ds[2].gt == 1).all() and ds[3].gt is None
    assert gt_files(tmp_path) == {"a": tmp_path / "a.label", "b": tmp_path / "b.bin.ann",
                                  "c": tmp_path / "c.gt.npy"}
    assert find_gt(tmp_path / "d.bin") is None
    assert len(ds.shard(1, 2)) == 2 and ds.shard(1, 2).frames[0].stem == "b"
    with pytest.raises(ValueError, match="shard"):
        ds.shard(2, 2)


def test_semantickitti_sequences_layout(tmp_path, frame):
    pts, lab = frame
    for seq in ("00", "08"):
        for i in range(2):
            io.write_kitti_bin(tmp_path / "sequences" / seq / "velodyne" / f"{i:06d}.bin", pts)
        io.write_label(tmp_path / "sequences" / seq / "labels" / "000000.label", lab)
    for path in (tmp_path / "sequences", tmp_path / "sequences" / "08",
                 tmp_path / "sequences" / "08" / "velodyne"):
        ds = Dataset(path)
        assert ds.layout == "semantickitti"
    ds = Dataset(tmp_path / "sequences")
    assert [r.name for r in ds.frames] == ["00/000000.bin", "00/000001.bin", "08/000000.bin",
                                           "08/000001.bin"]
    assert [r.gt_path is not None for r in ds.frames] == [True, False, True, False]
    assert find_gt(ds.frames[0].path) == ds.frames[0].gt_path
    plan = Outputs(ds, tmp_path / "out", (".label",))
    assert plan.path(ds.frames[2], ".label") == \
        tmp_path / "out" / "sequences" / "08" / "predictions" / "000000.label"


def test_label_folder_layout(tmp_path, frame):
    pts, _ = frame
    src = tmp_path / "frames"
    io.write_kitti_bin(src / "x.bin", pts[:, :3], )
    io.write_kitti_bin(src / "y.bin", pts[:, :3])
    labels = tmp_path / "labels"
    io.write_labels(labels / "x.npy", np.zeros(len(pts), np.int8))
    (labels / "label_config.json").write_text(json.dumps({"input": str(src), "xyz_only": True}))
    ds = Dataset(labels)
    assert ds.layout == "labels" and not ds.has_human_labels
    assert [r.gt_path is not None for r in ds.frames] == [True, False]
    assert ds.frames[0].xyz_only and len(ds[0].cloud) == len(pts)
    assert (ds[0].gt == 0).all()


def test_outputs_refuse_shared_names_and_inputs(tmp_path, frame):
    pts, _ = frame
    io.write_kitti_bin(tmp_path / "frame.bin", pts)
    io.write_cloud(tmp_path / "frame.pcd", pts)
    ds = Dataset(tmp_path)
    with pytest.raises(ValueError, match="would both write"):
        Outputs(ds, tmp_path / "out", (".npy",))
    one = Dataset(tmp_path / "frame.bin")
    with pytest.raises(ValueError, match="overwrite an input"):
        Outputs(one, tmp_path, (".bin",))
    Outputs(one, tmp_path / "out", (".npy",))  # fine


def test_resume_rule(tmp_path, frame):
    pts, _ = frame
    io.write_kitti_bin(tmp_path / "in" / "a.bin", pts)
    ds = Dataset(tmp_path / "in")
    out = tmp_path / "out"
    plan = Outputs(ds, out, (".npy",), resume=True)
    plan.prepare({"method": "height", "params": {"max_height": 0.3}}, ("method", "params"))
    (out / "config.json").write_text(json.dumps({"method": "height",
                                                 "params": {"max_height": 0.3}}))
    ref = ds.frames[0]
    assert not plan.done(ref)
    np.save(plan.path(ref, ".npy"), np.zeros(3, np.uint8))
    stale = out / ".a.npy.k2j4h1.tmp"
    stale.write_bytes(b"half")
    keep = out / ".hidden_but_mine"
    keep.write_bytes(b"x")
    assert plan.done(ref)
    plan.prepare({"method": "height", "params": {"max_height": 0.3}}, ("method", "params"))
    assert not stale.exists() and keep.exists()
    with pytest.raises(ValueError, match="records method"):
        plan.prepare({"method": "polar_grid", "params": {}}, ("method", "params"))
    assert not Outputs(ds, out, (".npy",), resume=False).done(ref)


def test_missing_path():
    with pytest.raises(FileNotFoundError, match="no such file or folder"):
        Dataset("/nonexistent/folder")
