import subprocess
import sys


def test_import_is_light():
    code = ("import sys, pcground; heavy = [m for m in ('torch', 'open3d', 'sklearn', 'numba', "
            "'matplotlib') if m in sys.modules]; print(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_version_exposed():
    import pcground

    assert pcground.__version__.count(".") == 2


def test_api_reference_lists_public_names():
    from pathlib import Path

    import pcground

    api = (Path(__file__).resolve().parents[1] / "docs" / "api.md").read_text()
    for name in pcground.__all__:
        if name != "__version__":
            assert f"pcground.{name}" in api, name


def test_registry_lookup_is_light():
    code = ("import sys, pcground; pcground.list_methods(); pcground.default_method(); "
            "heavy = [m for m in ('torch', 'open3d', 'sklearn', 'numba') if m in sys.modules]; "
            "print(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
