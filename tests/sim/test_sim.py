import time

import numpy as np
import pytest

from pcground import io, sim
from pcground.rings import elevation_deg, estimate_rings
from pcground.sensors import get_sensor, list_sensors

from conftest import data_path


def test_deterministic_per_seed():
    sc = sim.scenes.urban(seed=5)
    a, ga = sim.scan(sc, seed=1)
    b, gb = sim.scan(sim.scenes.urban(seed=5), seed=1)
    np.testing.assert_array_equal(a.xyz, b.xyz)
    np.testing.assert_array_equal(ga, gb)
    np.testing.assert_array_equal(a.attrs["semantic"], b.attrs["semantic"])
    c, _ = sim.scan(sc, seed=2)
    assert len(c) != len(a) or not np.array_equal(c.xyz, a.xyz)


def test_flat_plane_is_all_ground():
    cloud, ground = sim.scan(sim.scenes.flat(), seed=0)
    assert ground.all()
    z = cloud.xyz[:, 2]
    assert abs(np.median(z) + 1.73) < 0.01 and np.abs(z + 1.73).max() < 0.15
    # downward beams only: the upward beams see nothing
    el = elevation_deg(cloud.xyz)
    assert el.max() < 0


def test_wall_is_not_ground():
    cloud, ground = sim.scan(sim.scenes.flat(objects=True), seed=0)
    x, y = cloud.xyz[:, 0], cloud.xyz[:, 1]
    on_wall = (np.abs(x - 11.8) < 0.3) & (np.abs(y) < 2.9) & (cloud.xyz[:, 2] > -1.5)
    assert on_wall.sum() > 500
    assert not ground[on_wall].any()
    assert (cloud.attrs["semantic"][on_wall] == sim.CLASSES["building"]).all()
    # the wall hides the ground behind it
    behind = (x > 12.5) & (np.abs(y / x) < 0.15)
    assert behind.sum() == 0


@pytest.mark.parametrize("preset", ["urban", "suburban", "hilly", "offroad"])
def test_presets(preset):
    cloud, ground = sim.scan(sim.make_scene(preset, seed=0), seed=0)
    assert 80_000 < len(cloud) < 140_000
    assert 0.3 < ground.mean() < 0.995
    sem = cloud.attrs["semantic"]
    assert set(np.unique(sem[ground])) <= set(sim.GROUND_CLASSES)
    assert not set(np.unique(sem[~ground])) & set(sim.GROUND_CLASSES)
    assert np.all(np.diff(cloud.ring) >= 0)  # native order: ring by ring
    np.testing.assert_array_equal(estimate_rings(cloud.xyz), cloud.ring)
    if preset == "urban":
        names = {v: k for k, v in sim.CLASSES.items()}
        present = {names[c] for c in np.unique(sem)}
        assert {"road", "sidewalk", "curb", "car", "building", "vegetation", "pole"} <= present
    if preset == "hilly":
        z = cloud.xyz[ground, 2]
        assert np.ptp(z) > 2.0  # real relief


@pytest.mark.parametrize("name", list_sensors())
def test_every_sensor(name):
    prof = get_sensor(name)
    cloud, ground = sim.scan(sim.scenes.suburban(seed=1), sensor=prof, seed=0)
    assert cloud.ring.max() < prof.n_beams
    assert len(np.unique(cloud.ring)) >= prof.n_beams * 0.6
    assert ground.any() and (~ground).any()
    assert (np.hypot(cloud.xyz[:, 0], cloud.xyz[:, 1]) <= prof.max_range + 1).all()
    assert (cloud.intensity >= 0).all() and (cloud.intensity <= 1).all()


@pytest.mark.parametrize("roll,pitch", [(5.0, 0.0), (0.0, -4.0), (3.0, 3.0)])
def test_tilted_mount(roll, pitch):
    from baselines._common import mount_rotation

    mount = sim.Mount(height=2.0, roll_deg=roll, pitch_deg=pitch)
    cloud, ground = sim.scan(sim.scenes.flat(), seed=0, mount=mount)
    assert ground.all()
    z_sensor = cloud.xyz[:, 2]
    assert np.ptp(z_sensor) > 1.0  # the plane looks tilted to the sensor
    level = cloud.xyz.astype(np.float64) @ mount_rotation(roll, pitch).T
    assert np.abs(level[:, 2] + 2.0).max() < 0.15  # undoing the mount gives a level plane


def test_speed_is_practical():
    sc = sim.scenes.urban(seed=0)
    sim.scan(sc, seed=0)  # compile
    t = time.perf_counter()
    sim.scan(sc, seed=1)
    assert time.perf_counter() - t < 5.0  # the 1 s target is checked by benchmarks/


def test_statistics_match_real_kitti():
    real = []
    for stem in ("seq00_000000", "seq00_000001", "ssc_000720", "p3d_000056"):
        c = io.read_cloud(data_path("semantickitti", stem + ".bin"))
        real.append(c)
    simu = [sim.scan(sim.make_scene(p, seed=s), seed=s)[0]
            for p, s in (("urban", 0), ("urban", 1), ("suburban", 0), ("urban", 2))]

    def stats(clouds):
        n = np.median([len(c) for c in clouds])
        el = np.concatenate([elevation_deg(c.xyz) for c in clouds])
        d = np.concatenate([np.hypot(c.xyz[:, 0], c.xyz[:, 1]) for c in clouds])
        per_ring = np.median([np.median(np.bincount(estimate_rings(c))) for c in clouds])
        return n, np.percentile(el, [1, 99]), np.percentile(d, [10, 50, 90]), per_ring

    rn, rel, rd, rpr = stats(real)
    sn, sel, sd, spr = stats(simu)
    assert 0.8 < sn / rn < 1.2
    np.testing.assert_allclose(sel, rel, atol=1.5)
    assert np.all((sd / rd > 0.6) & (sd / rd < 1.6))
    assert 0.85 < spr / rpr < 1.15
