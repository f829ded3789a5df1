import numpy as np
import pytest

from pcground.sensors import custom_sensor, get_sensor, list_sensors


def test_builtin_profiles():
    names = list_sensors()
    for n in ("HDL-64E", "HDL-32E", "VLP-16", "VLP-32C", "OS1-64", "OS-128"):
        assert n in names
    beams = {"HDL-64E": 64, "HDL-32E": 32, "VLP-16": 16, "VLP-32C": 32, "OS1-64": 64,
             "OS-128": 128}
    for n, b in beams.items():
        p = get_sensor(n)
        assert p.n_beams == b
        assert np.all(np.diff(p.elevation_deg) < 0)
    k = get_sensor("hdl64e")
    assert k.mount_height == pytest.approx(1.73)
    assert k.elevation_deg[0] == pytest.approx(2.0) and k.elevation_deg[-1] == pytest.approx(-24.9)


def test_unknown_sensor_lists_valid():
    with pytest.raises(ValueError, match="HDL-64E"):
        get_sensor("HDL-99")


def test_custom_and_native_order():
    p = custom_sensor("mine", [-10, 5, 0], mount_height=2.0, native_ring_order="bottom_up")
    assert p.elevation_deg == (5.0, 0.0, -10.0)
    np.testing.assert_array_equal(p.to_native_rings(np.array([0, 2])), [2, 0])
    with pytest.raises(ValueError, match="duplicate"):
        custom_sensor("dup", [1, 1])
    with pytest.raises(ValueError, match="mount_height"):
        custom_sensor("bad", [1, 0], mount_height=-1)
