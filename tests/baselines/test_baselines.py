"""Behaviour of the classical baselines on known geometry, sensors, mounts and real frames."""

import numpy as np
import pytest

import pcground
from pcground import io, sim
from pcground.evaluation import evaluate, semantickitti_gt

from conftest import data_path

BASELINES = ["height", "polar_grid", "ring_breakpoint", "range_diff", "mrf"]


@pytest.fixture(scope="module")
def wall_scan():
    return sim.scan(sim.scenes.flat(objects=True), seed=0)


@pytest.mark.parametrize("method", BASELINES)
def test_flat_plane_and_wall(method, wall_scan):
    cloud, ground = wall_scan
    res = pcground.segment_ground(cloud, method=method)
    tall = cloud.xyz[:, 2] > -1.2  # wall points well above the floor
    assert res.mask[ground].mean() > 0.98
    assert res.mask[tall].mean() < 0.02


@pytest.mark.parametrize("method", BASELINES[1:])
@pytest.mark.parametrize("preset", ["urban", "hilly"])
def test_simulated_scenes(method, preset):
    cloud, ground = sim.scan(sim.make_scene(preset, seed=11), seed=11)
    m = evaluate(pcground.segment_ground(cloud, method=method), ground)
    assert m.f1 > (0.93 if preset == "urban" else 0.85), m


@pytest.mark.parametrize("method", BASELINES[1:])
@pytest.mark.parametrize("sensor", ["VLP-16", "HDL-32E", "OS-128"])
def test_other_sensor_profiles(method, sensor):
    cloud, ground = sim.scan(sim.scenes.suburban(seed=2), sensor=sensor, seed=2)
    m = evaluate(pcground.segment_ground(cloud, method=method, sensor=sensor), ground)
    assert m.f1 > 0.9, m


@pytest.mark.parametrize("method", BASELINES)
def test_tilted_mount_is_honoured(method):
    mount = sim.Mount(height=1.9, roll_deg=4.0, pitch_deg=-3.0)
    cloud, ground = sim.scan(sim.scenes.urban(seed=4), seed=4, mount=mount)
    plain = evaluate(pcground.segment_ground(cloud, method=method, sensor_height=1.9,
                                             roll_deg=0.0, pitch_deg=0.0), ground)
    fixed = evaluate(pcground.segment_ground(cloud, method=method, sensor_height=1.9,
                                             roll_deg=4.0, pitch_deg=-3.0), ground)
    res = pcground.segment_ground(cloud, method=method)  # everything detected
    auto = evaluate(res, ground)
    assert fixed.f1 > 0.9 and auto.f1 > 0.9
    assert fixed.f1 >= plain.f1 - 0.005
    assert auto.f1 >= fixed.f1 - 0.02
    det = res.params["detected"]
    assert abs(det["sensor_height"] - 1.9) < 0.1
    assert abs(det["roll_deg"] - 4.0) < 1.0 and abs(det["pitch_deg"] + 3.0) < 1.0


def test_bad_parameters():
    with pytest.raises(ValueError, match="variant"):
        pcground.make_segmenter("polar_grid", variant="x")
    with pytest.raises(ValueError, match="n_sectors"):
        pcground.make_segmenter("polar_grid", n_sectors=2.5)
    with pytest.raises(ValueError, match="bend_deg"):
        pcground.make_segmenter("ring_breakpoint", bend_deg=120)
    with pytest.raises(ValueError, match="label_max"):
        pcground.make_segmenter("mrf", label_min=1.0, label_max=1.0)
    with pytest.raises(ValueError, match="iterations"):
        pcground.make_segmenter("mrf", iterations=0)


def test_asvadi_variant(urban_scan):
    cloud, ground = urban_scan
    m = evaluate(pcground.segment_ground(cloud, method="polar_grid", variant="asvadi"), ground)
    assert m.f1 > 0.93


def test_scores_rank_ground_first(urban_scan):
    cloud, ground = urban_scan
    for method in BASELINES:
        m = evaluate(pcground.segment_ground(cloud, method=method), ground)
        assert m.ap > 0.95, (method, m.ap)


@pytest.mark.parametrize("method", BASELINES)
def test_real_semantickitti_frames(method):
    f1 = []
    for stem in ("seq00_000000", "p3d_000056"):
        p = data_path("semantickitti", stem + ".bin")
        c = io.read_cloud(p)
        gt = semantickitti_gt(io.read_label(p.with_suffix(".label"), len(c)))
        f1.append(evaluate(pcground.segment_ground(c, method=method), gt).f1)
    assert min(f1) > 0.93, f1


def test_native_ring_numbering_is_converted():
    c = io.read_cloud(data_path("other_sensors/nuscenes_hdl32e.pcd.bin"))
    a = pcground.segment_ground(c, method="range_diff", sensor="HDL-32E")
    b = pcground.segment_ground(pcground.as_cloud(c.xyz, intensity=c.intensity),
                                method="range_diff", sensor="HDL-32E")
    assert np.mean(a.mask == b.mask) > 0.99
