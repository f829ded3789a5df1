"""pcground.peers: the peers' mounting detection (the default) and their published settings."""

import numpy as np
import pytest

import pcground
from pcground import sim
from pcground.cloud import as_cloud
from pcground.evaluation import evaluate
from pcground.peers import LINEFIT_BUILTIN_HEIGHT, PUBLISHED


@pytest.fixture(scope="module")
def vlp16_low():
    """A VLP-16 mounted 0.9 m above the ground, 0.8 m above the cloud's origin (the cloud's
    ground at z = -0.1), pitched 2 degrees: what the published KITTI settings get wrong."""
    cloud, ground = sim.scan(sim.scenes.suburban(seed=8), sensor="VLP-16", seed=8,
                             mount=sim.Mount(height=0.9, pitch_deg=2.0))
    return as_cloud(cloud.xyz + np.float32([0, 0, 0.8]), intensity=cloud.intensity), ground


def test_linefit_builtin_height_is_the_plateau_of_the_builtin_configuration():
    """The built-in configuration segments a scan whose ground lies LINEFIT_BUILTIN_HEIGHT
    below the sensor as well as at +-0.07 m from it, and clearly worse 0.3 m off."""
    pytest.importorskip("linefit")
    from linefit import ground_seg

    cloud, ground = sim.scan(sim.scenes.urban(seed=1), sensor="HDL-64E", seed=1,
                             mount=sim.Mount(height=1.73))
    fn = ground_seg()

    def f1(h):
        xyz = cloud.xyz + np.float32([0, 0, 1.73 - h])
        return evaluate(np.asarray(fn.run(np.ascontiguousarray(xyz))).astype(bool), ground).f1

    at = f1(LINEFIT_BUILTIN_HEIGHT)
    assert at > 0.9
    for dh in (-0.07, 0.07):
        assert abs(f1(LINEFIT_BUILTIN_HEIGHT + dh) - at) < 0.01
    for dh in (-0.3, 0.3):
        assert f1(LINEFIT_BUILTIN_HEIGHT + dh) < at - 0.1


@pytest.mark.parametrize("name", ["patchworkpp", "linefit", "ransac"])
def test_peers_detect_the_mounting_by_default(name, vlp16_low):
    pytest.importorskip("linefit" if name == "linefit" else "numpy")
    if name == "patchworkpp":
        pytest.importorskip("pypatchworkpp")
    cloud, ground = vlp16_low
    auto = pcground.segment_ground(cloud, name)
    published = pcground.segment_ground(cloud, name, **PUBLISHED[name])
    det = auto.params["detected"]
    assert det["sensor_height"] == pytest.approx(0.9, abs=0.1)
    assert det["pitch_deg"] == pytest.approx(2.0, abs=0.7)
    assert "detected" not in published.params
    assert evaluate(auto, ground).f1 > 0.85
    assert evaluate(auto, ground).f1 > evaluate(published, ground).f1 + 0.05


def test_linefit_auto_with_a_toml_file(tmp_path, vlp16_low):
    """With a TOML file, "auto" levels the cloud and shifts its ground to the file's height
    (or writes the built-in height into a file that sets none): the same labels as the file
    on a cloud already in that frame."""
    pytest.importorskip("linefit")
    from pcground.autodetect import detect_setup

    cloud, ground = vlp16_low
    cfg = tmp_path / "lf.toml"
    cfg.write_text("[important]\nheight = 1.2\n[ground]\nmax_slope = 0.3\n")
    seg = pcground.make_segmenter("linefit", config_path=str(cfg), n_threads=1)
    assert seg.reference_height == 1.2 and seg.detects_sensor
    res = seg.segment(cloud)
    assert "detected" in res.params
    setup = detect_setup(cloud, need_rings=False)
    framed = setup.levelled_xyz(cloud.xyz, turn=False) + np.float32([0, 0, setup.height - 1.2])
    plain = pcground.make_segmenter("linefit", config_path=str(cfg), n_threads=1,
                                    sensor_height=None)
    np.testing.assert_array_equal(res.mask, plain.segment(framed).mask)
    assert evaluate(res, ground).f1 > evaluate(plain.segment(cloud), ground).f1 + 0.05
    none = pcground.make_segmenter("linefit", n_threads=1)
    assert f"height = {LINEFIT_BUILTIN_HEIGHT!r}" in none.config.toml()
    with pytest.raises(ValueError, match="sensor_height"):
        pcground.make_segmenter("linefit", sensor_height="tall")
    bad = tmp_path / "bad.toml"
    bad.write_text("[important]\nheight = -1.0\n")
    with pytest.raises(ValueError, match="positive"):
        pcground.make_segmenter("linefit", config_path=str(bad))


def test_quiet_stdout_from_many_threads_leaves_stdout_in_place():
    """Each thread swaps file descriptor 1 for /dev/null and back; without the lock two
    threads at once could leave the process writing to /dev/null for good."""
    import os
    import threading
    import time

    from pcground.peers import _quiet_stdout

    before = os.fstat(1)

    def work():
        for _ in range(20):
            with _quiet_stdout():
                time.sleep(0.001)

    threads = [threading.Thread(target=work) for _ in range(6)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    after = os.fstat(1)
    assert (after.st_dev, after.st_ino) == (before.st_dev, before.st_ino)
