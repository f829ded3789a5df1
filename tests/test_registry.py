"""The method registry: one table, light listing, plug-ins through entry points."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

import pcground
from pcground import registry


def test_every_builtin_is_listed_when_its_package_is_there():
    names = set(pcground.list_methods())
    for name, b in registry.BUILTIN_METHODS.items():
        assert (name in names) == registry._available(b.requires), name
    assert {"cnn", "height", "polar_grid", "ring_breakpoint", "range_diff", "mrf"} <= names


def test_builtin_targets_resolve_to_their_names():
    for name in pcground.list_methods():
        if name in registry.BUILTIN_METHODS:
            cls = pcground.get_method(name)
            assert cls.name == name
            # only peers with a documented race may relax the conformance equality checks
            assert cls.deterministic or name == "linefit", name


def test_applicable_params():
    assert registry.applicable_params("height", {"sensor": "VLP-16", "iterations": 3,
                                                 "sensor_height": None}) == {"sensor": "VLP-16"}
    assert "sensor" not in registry.applicable_params("ransac", {"sensor": "VLP-16"})
    assert registry.method_parameters("height")[0] == "sensor"


def _plugin(tmp_path, name, target):
    dist = tmp_path / "fakeplugin-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: fakeplugin\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(f"[pcground.methods]\n{name} = {target}\n")
    (tmp_path / "fakeplugin.py").write_text(textwrap.dedent('''
        from dataclasses import dataclass
        import numpy as np
        from pcground.methods import GroundSegmenter, MethodConfig

        @dataclass(frozen=True)
        class AllGroundConfig(MethodConfig):
            pass

        class AllGround(GroundSegmenter):
            name = "all_ground"
            Config = AllGroundConfig

            def _segment(self, cloud, timings):
                return np.ones(len(cloud), np.float32), np.ones(len(cloud), bool)
    '''))


def _run(tmp_path, code):
    env_path = f"{tmp_path}"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={"PYTHONPATH": env_path, "PATH": "/usr/bin:/bin"}, check=True)
    return out.stdout.strip(), out.stderr


def test_third_party_entry_point_registers_lazily(tmp_path):
    _plugin(tmp_path, "all_ground", "fakeplugin:AllGround")
    out, _ = _run(tmp_path, "import sys, pcground; names = pcground.list_methods(); "
                            "print('all_ground' in names, 'fakeplugin' in sys.modules); "
                            "r = pcground.segment_ground([[1.0, 2.0, 3.0]], method='all_ground'); "
                            "print(r.mask.tolist())")
    assert out.splitlines() == ["True False", "[True]"]


def test_entry_point_cannot_replace_a_builtin(tmp_path):
    _plugin(tmp_path, "height", "fakeplugin:AllGround")
    out, err = _run(tmp_path, "import pcground; print(pcground.get_method('height').__name__)")
    assert out == "HeightSegmenter" and "built-in method" in err


def test_register_method_at_run_time():
    from pcground.methods import GroundSegmenter

    class Nothing(GroundSegmenter):
        name = "nothing_test"

        def _segment(self, cloud, timings):
            import numpy as np

            return np.zeros(len(cloud), np.float32), np.zeros(len(cloud), bool)

    registry.register_method("nothing_test", Nothing)
    try:
        assert "nothing_test" in pcground.list_methods()
        assert not pcground.segment_ground([[1.0, 2.0, -1.7]], method="nothing_test").mask[0]
    finally:
        registry._registry.pop("nothing_test")
    with pytest.raises(ValueError, match="non-empty"):
        registry.register_method("", Nothing)
