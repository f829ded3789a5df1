"""The layout rules of docs/architecture.md, read from the source (nothing is imported)."""

from __future__ import annotations

import ast
import configparser
import re

from _imports import ROOT, cycles, import_graph, project_modules

# the command line and its ``python -m pcground`` entry point are not library modules
LIBRARY = [m for m in project_modules() if not (m in ("pcground.cli", "pcground.__main__")
                                                or m.startswith("pcground.cli."))]


def test_import_graph_has_no_cycle():
    found = cycles(import_graph())
    assert found == [], f"import cycles: {found}"


def test_cycle_finder_finds_a_cycle():
    # the checker itself must be able to fail
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(g) == [["a", "b", "c"]]


def test_no_library_module_imports_the_cli():
    g = import_graph()
    bad = {m: sorted(t for t in g[m] if t == "pcground.cli" or t.startswith("pcground.cli."))
           for m in LIBRARY}
    bad = {m: t for m, t in bad.items() if t}
    assert bad == {}, f"library modules importing the CLI: {bad}"


def test_graph_sees_function_local_imports(tmp_path):
    # a function-local import counts: autolabel's relative imports resolve to modules
    g = import_graph()
    assert "pcground.datasets" in g["pcground.autolabel"]
    assert "pcground.registry" in g["pcground.methods"]


def _library_sources():
    mods = project_modules()
    for m in LIBRARY:
        yield m, mods[m].read_text()


def _string_constants(src: str):
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            yield node.value


def test_one_home_for_file_suffixes():
    # the format table is the only place that spells the file endings
    homes = {"pcground.io.formats"}
    for m, src in _library_sources():
        if m in homes:
            continue
        consts = set(_string_constants(src))
        assert not consts & {".pcd.bin", ".bin.ann", ".gt.npy", ".ann"}, m


def test_one_home_for_the_ring_rule():
    for m, src in _library_sources():
        if m in ("pcground.rings", "pcground.sensors"):  # the rule and the profiles' numbering
            continue
        assert "from_native_rings" not in src, f"{m} converts native rings itself"
        assert "ring_numbering\") ==" not in src and "ring_numbering') ==" not in src, m


def test_one_home_for_label_constants():
    for m, src in _library_sources():
        if m == "pcground.labels":
            continue
        tree = ast.parse(src)
        for node in ast.walk(tree):
            if isinstance(node, ast.Assign):
                names = [t.id for t in node.targets if isinstance(t, ast.Name)]
                names += [e.id for t in node.targets if isinstance(t, ast.Tuple)
                          for e in t.elts if isinstance(e, ast.Name)]
                assert not set(names) & {"LABEL_GROUND", "SEMANTICKITTI_GROUND", "ABSTAIN",
                                         "SEMANTIC_MASK", "VEGETATION"}, m


def test_builtin_methods_are_listed_once():
    # built-ins live in the registry table only; setup.cfg's entry points are for plug-ins
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / "setup.cfg")
    eps = cfg.get("options.entry_points", "pcground.methods", fallback="")
    assert eps.strip() == ""
    src = (ROOT / "pcground" / "registry.py").read_text()
    for name in ("cnn", "height", "polar_grid", "ring_breakpoint", "range_diff", "mrf",
                 "patchworkpp", "patchwork", "linefit", "ransac"):
        assert f'"{name}": Builtin(' in src
    target = re.compile(r"[\"'][a-z_.]+:[A-Za-z]+Segmenter[\"']")
    for m, text in _library_sources():
        if m != "pcground.registry":
            assert not target.search(text), f"{m} names a method class by import path"


def test_readme_layout_names_existing_paths():
    readme = (ROOT / "README.md").read_text()
    table = readme[readme.index("## Layout"):]
    for line in table.splitlines():
        if line.startswith("| `"):
            for cell in line.split("|")[1].split(","):
                path = cell.strip().strip("`")
                if "/" in path or path.endswith(".py"):
                    if not path.endswith("/") and "/" not in path:
                        path = "pcground/" + path
                    assert (ROOT / path.rstrip("/")).exists(), path
