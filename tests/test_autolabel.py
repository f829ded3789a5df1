import numpy as np
import pytest

from pcground import io, sim
from pcground.autolabel import ABSTAIN, AutoLabelConfig, AutoLabeler, read_labels
from pcground.cli import main
from pcground.evaluation import semantickitti_gt

from conftest import data_path


def _precision(lab, gt):
    k = gt >= 0
    gp = ((lab == 1) & (gt == 1)).sum() / max(1, ((lab == 1) & k).sum())
    npr = ((lab == 0) & (gt == 0)).sum() / max(1, ((lab == 0) & k).sum())
    return gp, npr, (lab[k] != ABSTAIN).mean()


def test_simulated_labels_precise(urban_scan):
    cloud, ground = urban_scan
    lab = AutoLabeler().label(cloud)
    gp, npr, cov = _precision(lab, ground.astype(np.int8))
    assert gp > 0.98 and npr > 0.98 and cov > 0.85


def test_abstains_on_invalid_and_far(urban_scan):
    cloud, _ = urban_scan
    pts = cloud.to_numpy(("intensity",))
    pts[:10] = np.nan
    lab = AutoLabeler(max_range=20.0).label(pts)
    assert (lab[:10] == ABSTAIN).all()
    far = np.hypot(pts[:, 0], pts[:, 1]) > 20
    assert (lab[far] == ABSTAIN).all()
    assert AutoLabeler().label(np.zeros((0, 3), np.float32)).shape == (0,)


def test_config_validation():
    with pytest.raises(ValueError, match="ground_min"):
        AutoLabelConfig(ground_min=0.3)
    with pytest.raises(ValueError, match="not in use"):
        AutoLabelConfig(methods=("height",), params={"mrf": {}})
    with pytest.raises(ValueError, match="unknown method"):
        AutoLabeler(methods=("nope",))


def test_real_frames_precision_and_coverage():
    gps, nps, covs = [], [], []
    labeler = AutoLabeler()
    for stem in ("seq00_000000", "ssc_001500", "p3d_000056"):
        p = data_path("semantickitti", stem + ".bin")
        c = io.read_cloud(p)
        gt = semantickitti_gt(io.read_label(p.with_suffix(".label"), len(c)))
        gp, npr, cov = _precision(labeler.label(c), gt)
        gps.append(gp)
        nps.append(npr)
        covs.append(cov)
    assert min(gps) >= 0.98 and min(nps) >= 0.98 and min(covs) >= 0.85


def test_cli_label_shards_and_resume(tmp_path, capsys):
    d = tmp_path / "frames"
    for i in range(3):
        c, _ = sim.scan(sim.scenes.suburban(seed=i), seed=i)
        io.write_kitti_bin(d / f"{i:06d}.bin", c.to_numpy(("intensity",)))
    out = tmp_path / "labels"
    assert main(["label", str(d), "--out", str(out), "--shard", "0/2", "-q",
                 "--methods", "polar_grid,height"]) == 0
    assert sorted(p.name for p in out.glob("*.npy")) == ["000000.npy", "000002.npy"]
    assert main(["label", str(d), "--out", str(out), "--resume", "-q", "--workers", "2",
                 "--methods", "polar_grid,height"]) == 0
    assert "skipped 2 finished" in capsys.readouterr().out
    n = len(io.read_kitti_bin(d / "000001.bin"))
    lab = read_labels(out / "000001.npy", n)
    assert set(np.unique(lab)) <= {-1, 0, 1} and (lab == 1).any() and (lab == 0).any()
    assert (out / "label_config.json").exists()
    assert main(["label", str(d), "--out", str(out), "--shard", "3/2"]) == 2
    assert main(["label", str(d), "--out", str(out), "--methods", "nope"]) == 2
    with pytest.raises(io.FormatError, match="labels for"):
        read_labels(out / "000001.npy", n + 1)
