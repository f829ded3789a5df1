"""The benchmark scripts' own bookkeeping (benchmarks/bench_cv.py; bench_cnn.py's and
bench_encoding.py's measuring helpers): which recipe variant a run is, where its runs are cached
and which grid point it installs, how a ratio or a memory figure is taken. The scripts' figures
come from running them (docs/); these tests keep their caches from handing out the wrong runs
and their helpers from measuring the wrong thing."""

import argparse
import contextlib
import importlib
import sys
import time
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


@contextlib.contextmanager
def _benchmarks_on_path():
    """``benchmarks/`` on the import path meanwhile (the scripts import one another)."""
    sys.path.insert(0, str(BENCH))
    try:
        yield
    finally:
        sys.path.remove(str(BENCH))


@pytest.fixture(scope="module")
def bench_cv():
    with _benchmarks_on_path():
        yield importlib.import_module("bench_cv")


def _args(bench_cv, **changes):
    base = dict(range_weight=0.0, labeller="vote", columns=360, self_train="none",
                pretrain_steps=bench_cv.PRETRAIN_STEPS, finetune_steps=bench_cv.FINETUNE_STEPS,
                sim=bench_cv.SIM_SCANS)
    return argparse.Namespace(**{**base, **changes})


def test_variants_name_every_setting_that_differs_from_the_recipe(bench_cv):
    assert bench_cv._variant(_args(bench_cv)) == ""
    assert bench_cv._variant(_args(bench_cv, pretrain_steps=1600)) == "pt1600"
    assert bench_cv._variant(_args(bench_cv, finetune_steps=600)) == "ft600"
    assert bench_cv._variant(_args(bench_cv, columns=720, sim=0)) == "c720-sim0"
    assert bench_cv._variant(_args(bench_cv, fill="column")) == "fill-column"
    assert bench_cv._variant(_args(bench_cv, fill="ring")) == ""
    assert bench_cv._variant(_args(bench_cv, extra_channels="valid,z_range")) == \
        "x-valid+z_range"
    assert bench_cv._variant(_args(bench_cv, extra_channels="")) == ""
    with pytest.raises(ValueError, match="extra channels"):
        bench_cv._variant(_args(bench_cv, extra_channels="valid,curvature"))
    assert bench_cv._variant(_args(bench_cv, labeller="patchworkpp",
                                   range_weight=1.0)) == "rw1-lab-patchworkpp"
    assert bench_cv._variant(_args(bench_cv, seed=0)) == ""
    assert bench_cv._variant(_args(bench_cv, seed=1)) == "seed1"
    assert bench_cv._variant(_args(bench_cv, seed=1, average_last=0.33)) == "seed1-avg0.33"
    # another seed pre-trains anew (the seed enters pre-training)
    assert bench_cv._pretrain_dir(Path("o"), _args(bench_cv, seed=1), "L04-conv-dec") == \
        Path("o/models-seed1/L04-conv-dec/pretrain")


def test_a_finetuning_variant_starts_from_the_pretraining_without_it(tmp_path, bench_cv):
    """Pre-training does not depend on the fine-tuning steps: ``--finetune-steps 600`` keeps
    its own fold runs but reuses the recipe's pre-training; every other setting pre-trains
    anew."""
    out = tmp_path
    recipe = _args(bench_cv)
    ft = _args(bench_cv, finetune_steps=600)
    assert bench_cv._models_dir(out, ft) == out / "models-ft600"
    assert bench_cv._pretrain_dir(out, ft, "L05+deconv") == \
        bench_cv._pretrain_dir(out, recipe, "L05+deconv") == out / "models/L05+deconv/pretrain"
    pt_ft = _args(bench_cv, pretrain_steps=1600, finetune_steps=600)
    assert bench_cv._pretrain_dir(out, pt_ft, "L03+deconv-inc") == \
        out / "models-pt1600/L03+deconv-inc/pretrain"
    assert bench_cv._pretrain_dir(out, _args(bench_cv, sim=48), "L05+deconv") == \
        out / "models-sim48/L05+deconv/pretrain"
    assert ft.finetune_steps == 600  # the caller's arguments are not changed
    # weight averaging acts on the fine-tuning only: the recipe's (or the seed's) pre-training
    avg = _args(bench_cv, average_last=0.33)
    assert bench_cv._models_dir(out, avg) == out / "models-avg0.33"
    assert bench_cv._pretrain_dir(out, avg, "L04-conv-dec") == out / "models/L04-conv-dec/pretrain"
    # so does the boundary-aware loss
    bw = _args(bench_cv, boundary_weight=5.0)
    assert bench_cv._models_dir(out, bw) == out / "models-bw5"
    assert bench_cv._pretrain_dir(out, bw, "L04-conv-dec") == out / "models/L04-conv-dec/pretrain"
    assert bench_cv.build_parser().parse_args(["--boundary-weight", "2"]).boundary_weight == 2.0
    assert bench_cv._pretrain_dir(out, _args(bench_cv, average_last=0.33, seed=1),
                                  "L04-conv-dec") == out / "models-seed1/L04-conv-dec/pretrain"


def test_grid_ties_go_to_the_documented_side(bench_cv):
    grid = bench_cv._grid((0, 0.2), (0.5, 0.3), ((0, 0.04), (30, 0.04)), (0.0, 0.5))
    assert len(grid) == 16
    fits = dict.fromkeys(grid, 0.9)
    # everything tied: the larger far gain (FAR_TIE), then the larger threshold, the smaller
    # height, the veto off; without the margin the smaller gain
    assert bench_cv._best(grid, fits) == (0, 0.5, 0, 0.04, 0.5)
    assert bench_cv._best(grid, fits, far_tie=0.0) == (0, 0.5, 0, 0.04, 0.0)
    fits[(0.2, 0.3, 30, 0.04, 0.5)] = 0.95
    assert bench_cv._best(grid, fits) == (0.2, 0.3, 30, 0.04, 0.5)
    # a larger far gain within FAR_TIE of the best fit wins; outside it, the best fit does
    tie = bench_cv.FAR_TIE
    fits = dict.fromkeys(grid, 0.9)
    fits[(0.2, 0.3, 0, 0.04, 0.0)] = 0.95
    fits[(0, 0.5, 30, 0.04, 0.5)] = 0.95 - 0.5 * tie
    assert bench_cv._best(grid, fits) == (0, 0.5, 30, 0.04, 0.5)
    assert bench_cv._best(grid, fits, far_tie=0.0) == (0.2, 0.3, 0, 0.04, 0.0)
    fits[(0, 0.5, 30, 0.04, 0.5)] = 0.95 - 2 * tie
    assert bench_cv._best(grid, fits) == (0.2, 0.3, 0, 0.04, 0.0)
    # among the tied points of the largest gain, the usual rule
    fits[(0.2, 0.5, 0, 0.04, 0.5)] = 0.95 - 0.2 * tie
    fits[(0.2, 0.3, 0, 0.04, 0.5)] = 0.95 - 0.1 * tie
    assert bench_cv._best(grid, fits) == (0.2, 0.3, 0, 0.04, 0.5)
    # without a far gain in the grid there is no margin
    small = bench_cv._grid((0, 0.2), (0.5, 0.3))
    sfits = dict.fromkeys(small, 0.9)
    sfits[(0.2, 0.3)] = 0.9 + 0.5 * tie
    assert bench_cv._best(small, sfits) == (0.2, 0.3)


def test_the_nested_choice_of_the_fine_tuning_length(bench_cv):
    """benchmarks/cv_nested_steps.py: the best inner mean wins, ties go to the recipe's
    length, then to the shorter one; its runs live beside bench_cv's."""
    nested = importlib.import_module("cv_nested_steps")
    recipe = bench_cv.FINETUNE_STEPS
    shorter, longer, longest = recipe // 2, recipe * 2, recipe * 4
    assert nested.pick_steps({shorter: 0.97, recipe: 0.96}) == shorter
    assert nested.pick_steps({longer: 0.97, recipe: 0.96}) == longer
    assert nested.pick_steps({shorter: 0.96, recipe: 0.96, longer: 0.96}) == recipe
    assert nested.pick_steps({longest: 0.95, longer: 0.95}) == longer
    args = nested._args(Path("/x"), longer, None)
    assert bench_cv._models_dir(Path("/x"), args) == Path(f"/x/models-ft{longer}")
    assert bench_cv._models_dir(Path("/x"), nested._args(Path("/x"), recipe, None)) == \
        Path("/x/models")
    assert bench_cv._pretrain_dir(Path("/x"), args, "L05+deconv") == \
        Path("/x/models/L05+deconv/pretrain")


def test_the_nested_choice_of_the_nets_takes_the_fastest_within_the_margin(bench_cv):
    """pick_config: the fastest configuration whose mean F1 is within MARGIN (0.002) of the
    best; a slower one only where it beats every faster one by more than that."""
    nested = importlib.import_module("cv_nested_steps")
    assert nested.MARGIN == 0.002
    assert list(nested.CONFIGS)[:3] == ["L03+deconv-inc", "L04-conv-dec", "L05+deconv"]
    assert nested.CONFIGS["pair"] == ("L05+deconv", "L03+deconv-inc")
    scores = {"L03+deconv-inc": 0.9843, "L04-conv-dec": 0.9887, "L05+deconv": 0.9878,
              "pair": 0.9864}
    assert nested.pick_config(scores) == "L04-conv-dec"
    assert nested.pick_config({**scores, "L03+deconv-inc": 0.9868}) == "L03+deconv-inc"
    assert nested.pick_config({**scores, "pair": 0.9908}) == "pair"
    assert nested.pick_config({"L05+deconv": 0.97, "pair": 0.9719}) == "L05+deconv"
    assert nested.pick_config({"pair": 0.95}) == "pair"


def test_the_nested_cache_keeps_every_evaluation(tmp_path, bench_cv):
    """A rerun repeats no evaluation: the cache reads back what it saved, and a cache made with
    another grid is not used."""
    nested = importlib.import_module("cv_nested_steps")
    c = nested._Cache(tmp_path / "c.json", 400)
    c.inner[c.key("L04-conv-dec", "ssc", 150)] = 0.98
    c.outer[c.key("L04-conv-dec", "ssc", 150)] = [[0.15, 0.3, 20, 0.04, 0.0], 0.99, [5, 7]]
    c.save()
    back = nested._Cache(tmp_path / "c.json", 400)
    assert back.inner == {"L04-conv-dec|ssc|150": 0.98}
    assert back.outer["L04-conv-dec|ssc|150"][2] == [5, 7]
    assert nested._Cache(tmp_path / "c.json", 80).inner == {}
    # another choice rule (the far-gain tie margin) chooses other settings: not used either
    assert back.rule == {"far_tie": bench_cv.FAR_TIE}
    assert nested._Cache(tmp_path / "c.json", 400, {"far_tie": 0.0}).inner == {}


def test_every_model_installs_alone_with_the_far_gain_only_where_it_helps(bench_cv):
    """The shipped nets install alone: the pair's row is never installed, even when it scores
    higher; the far-range calibration comes with the weights only where its row's mean is
    within FAR_TIE of the row's without it, and never with --no-far."""
    base = "CV recipe L05+deconv + refinement + threshold + steep veto"
    table = {f"{base} (per fold: a)": {"mean": 0.980},
             f"{base} + far gain (per fold: b)": {"mean": 0.981},
             "CV recipe L05+deconv averaged with L03+deconv-inc + refinement + threshold + "
             "steep veto (per fold: c)": {"mean": 0.99},
             "CV recipe L05+deconv, int8 + refinement + threshold + steep veto (d)": {"mean": 1.0}}
    args = argparse.Namespace(no_steep=False, no_far=False)
    assert bench_cv.install_row(table, "L05+deconv", args) == \
        (f"{base} + far gain (per fold: b)", True)
    table[f"{base} + far gain (per fold: b)"]["mean"] = 0.980 - 0.5 * bench_cv.FAR_TIE
    assert bench_cv.install_row(table, "L05+deconv", args) == \
        (f"{base} + far gain (per fold: b)", True)
    table[f"{base} + far gain (per fold: b)"]["mean"] = 0.980 - 2 * bench_cv.FAR_TIE
    assert bench_cv.install_row(table, "L05+deconv", args) == (f"{base} (per fold: a)", False)
    table[f"{base} + far gain (per fold: b)"]["mean"] = 0.99
    assert bench_cv.install_row(table, "L05+deconv", argparse.Namespace(
        no_steep=False, no_far=True)) == (f"{base} (per fold: a)", False)
    with pytest.raises(SystemExit, match="L04-conv-dec"):
        bench_cv.install_row(table, "L04-conv-dec", args)
    assert bench_cv.DEFAULT_MODEL == "L04-conv-dec"


def test_a_variant_or_partial_run_never_replaces_the_recipes_table(bench_cv):
    """``cv.md`` / ``cv.json`` hold the full recipe's table (what the shipped weights follow);
    a variant writes ``cv-<variant>.*`` and a recipe run with rows left out ``cv-partial.*``."""
    skips = dict(skip_fixed=False, no_steep=False, no_far=False, no_int8=False,
                 models=",".join(bench_cv.RECIPE_MODELS))
    out = Path("o")
    assert bench_cv.table_paths(out, _args(bench_cv, **skips)) == (out / "cv.md",
                                                                   out / "cv.json")
    assert bench_cv.table_paths(out, _args(bench_cv, **{**skips, "sim": 0})) == (
        out / "cv-sim0.md", out / "cv-sim0.json")
    for flag in ("skip_fixed", "no_steep", "no_far", "no_int8"):
        md, js = bench_cv.table_paths(out, _args(bench_cv, **{**skips, flag: True}))
        assert (md.name, js.name) == ("cv-partial.md", "cv-partial.json"), flag
    for models in ("L04-conv-dec", "L05+deconv,L03+deconv-inc"):
        assert bench_cv.table_paths(out, _args(bench_cv, **{**skips, "models": models}))[
            0].name == "cv-partial.md", models
    # more nets than the recipe's: the recipe's table, with the extra rows
    more = ",".join(bench_cv.RECIPE_MODELS) + ",L03+deconv-inc-multich"
    assert bench_cv.table_paths(out, _args(bench_cv, **{**skips, "models": more}))[0].name == \
        "cv.md"
    # a variant with rows left out keeps its variant's name
    assert bench_cv.table_paths(out, _args(bench_cv, **{**skips, "seed": 1,
                                                       "no_int8": True}))[0].name == \
        "cv-seed1.md"


def test_balanced_fine_tuning_weighs_every_source_equally(bench_cv):
    """``--balance-sources`` repeats each source's frames up to the least common multiple of
    the sources' frame counts (training draws frames uniformly), and reuses the recipe's
    pre-training (a fine-tuning variant)."""
    from collections import Counter
    from types import SimpleNamespace

    fine = [SimpleNamespace(name=n) for n in ("seq00_000000.bin", "seq00_000001.bin",
                                              "seq00_000002.bin", "ssc_000720.bin",
                                              "ssc_001500.bin", "p3d_000056.bin")]
    out = bench_cv.balanced(fine)
    per_source = Counter(f.name.split("_")[0] for f in out)
    assert per_source == {"seq00": 6, "ssc": 6, "p3d": 6}
    assert Counter(f.name for f in out)["seq00_000001.bin"] == 2
    assert Counter(f.name for f in out)["p3d_000056.bin"] == 6
    assert bench_cv.balanced(fine[:3]) == fine[:3]     # one source: unchanged
    args = _args(bench_cv, balance_sources=True)
    assert bench_cv._variant(args) == "bal"
    assert bench_cv._pretrain_dir(Path("o"), args, "L04-conv-dec") == \
        Path("o/models/L04-conv-dec/pretrain")


@pytest.mark.parametrize("flag", (["--balance-sources"], ["--average-last", "0.33"],
                                  ["--fill", "column"]))
def test_self_training_refuses_the_fine_tuning_variants(bench_cv, monkeypatch, capsys, flag):
    """Self-training continues from the recipe's fold weights with its own frame mix: a
    fine-tuning variant flag with it would name runs it did not make, so it is refused before
    anything is read or trained."""
    monkeypatch.setattr(sys, "argv", ["bench_cv.py", "--train", "--self-train", "teacher",
                                      *flag])
    with pytest.raises(SystemExit) as err:
        bench_cv.main()
    assert err.value.code == 2
    assert "--self-train takes neither" in capsys.readouterr().err


def test_each_engine_alternates_with_the_reference_on_its_own():
    """bench_cnn's interleaved timing: every timed call of an engine comes right after the
    reference on the same frame, and an engine's calls are never mixed with another's (torch's
    spinning threads would slow whatever runs next)."""
    with _benchmarks_on_path():
        bench_cnn = importlib.import_module("bench_cnn")
    calls = []

    def fn(name):
        return lambda a: calls.append((name, a))

    frames = ["f0", "f1", "f2"]
    ratios, ref_ms = bench_cnn.alternate({"a": fn("a"), "b": fn("b")}, fn("ref"), frames, 2)
    assert set(ratios) == {"a", "b"} and all(v > 0 for v in ratios.values()) and ref_ms > 0
    names = [c[0] for c in calls]
    # per engine: warm-up + rounds, each a (reference, engine) pair on the same frame
    per_engine = 2 * len(frames) * (1 + 2)
    assert len(calls) == 2 * per_engine
    assert names[:per_engine] == ["ref", "a"] * (per_engine // 2)
    assert names[per_engine:] == ["ref", "b"] * (per_engine // 2)
    for (r, fa), (e, fb) in zip(calls[::2], calls[1::2]):
        assert r == "ref" and e in "ab" and fa == fb


def test_the_load_figures_take_each_cycle_against_its_own_idle_block():
    """bench_cnn's load part: each cycle's slowdown is its loaded block over the idle block of
    the same cycle, and one cycle in an odd phase of the machine (here the reference's idle
    block slow) moves that cycle's figures only: the result is the median over the cycles."""
    with _benchmarks_on_path():
        bench_cnn = importlib.import_module("bench_cnn")
    ref = "Patchwork++"
    cycles = [({ref: 15.0, "m": 4.0}, {ref: 15.0, "m": 5.0}),
              ({ref: 24.0, "m": 4.0}, {ref: 15.0, "m": 5.0}),   # the reference's idle slow
              ({ref: 15.0, "m": 4.4}, {ref: 16.5, "m": 6.6})]
    out = bench_cnn.load_slowdowns(cycles)
    assert out[ref][2:4] == (1.0, 1.0) and out[ref][4] == [1.0, 1.0, 1.0]
    idle, loaded, slow, rel, each = out["m"]
    assert (idle, loaded, slow) == (4.0, 5.0, 1.25)
    assert each == pytest.approx([1.25, 1.25 / 0.625, 1.5 / 1.1])
    # the median of the cycles' own ratios: not 2.0 (the odd cycle alone), nor 1.25 (the
    # ratio of the medians, which pairs blocks of different cycles)
    assert rel == pytest.approx(1.5 / 1.1)
    # the old single pair of blocks would have taken that cycle alone
    assert bench_cnn.load_slowdowns(cycles[1:2])["m"][3] == pytest.approx(2.0)


def test_the_kept_patchwork_reference_makes_one_instance(monkeypatch):
    """bench_cnn's second reference: one Patchwork++ instance for every frame (as on a
    sequence), against pw_mask's new instance per frame; both give the ground indices' mask."""
    import types

    with _benchmarks_on_path():
        bench_cnn = importlib.import_module("bench_cnn")
    made = []

    class FakePW:
        def __init__(self, params):
            made.append(self)
            self.n = 0

        def estimateGround(self, pts):
            assert pts.dtype == np.float32 and pts.flags.c_contiguous
            self.n = len(pts)

        def getGroundIndices(self):
            return np.arange(0, self.n, 2)

    fake = types.SimpleNamespace(Parameters=lambda: types.SimpleNamespace(verbose=True),
                                 patchworkpp=FakePW)
    monkeypatch.setitem(sys.modules, "pypatchworkpp", fake)
    run = bench_cnn.pw_kept()
    frames = [np.zeros((5, 4), np.float64), np.zeros((4, 4), np.float32)]
    masks = [run(f) for f in frames for _ in range(2)]
    assert len(made) == 1
    assert [m.tolist() for m in masks[::2]] == [[True, False, True, False, True],
                                                [True, False, True, False]]
    for f in frames:
        bench_cnn.pw_mask(f)
    assert len(made) == 3   # a new instance per call


def test_stage_line_reads_the_stages_and_what_they_leave():
    """bench_cnn's per-stage row: each stage's median ms and share of the reference, and
    ``other`` = the total's median less the stages' medians (never negative)."""
    with _benchmarks_on_path():
        bench_cnn = importlib.import_module("bench_cnn")
    acc = {"detect": [1.0, 3.0, 2.0], "infer": [4.0, 4.0, 4.0], "total": [8.0, 9.0, 10.0]}
    line = bench_cnn.stage_line(acc, 20.0)
    assert "detect 2.00 (0.100x)" in line and "infer 4.00 (0.200x)" in line
    assert "other 3.00 (0.150x)" in line and line.endswith("total 9.00 ms")
    assert "other 0.00" in bench_cnn.stage_line({"a": [5.0], "total": [4.0]}, 10.0)


def test_the_cold_call_names_the_kernels_compiled_and_the_slowest(monkeypatch):
    """bench_cnn's first-call part: the kernels numba compiled in the process (found by their
    compile timers: a kernel compiled here counts, one loaded from the cache does not), and a
    line naming how many and the slowest."""
    with _benchmarks_on_path():
        bench_cnn = importlib.import_module("bench_cnn")
    assert bench_cnn.compile_line({}) == "no kernel compiled in the process"
    line = bench_cnn.compile_line({"a.x": 0.5, "b.y": 1.5, "c.z": 1.0}, top=2)
    assert line.startswith("3 kernels compiled") and line.endswith("b.y 1.50, c.z 1.00")

    import numpy as np
    from numba import njit

    from pcground._kernels import mount

    def probe(a):
        return a.sum()

    probe.__module__ = mount.__name__
    disp = njit(cache=False)(probe)
    monkeypatch.setattr(mount, "probe_kernel", disp, raising=False)
    assert "mount.probe_kernel" not in bench_cnn.kernel_compile_times()  # not compiled yet
    disp(np.arange(3.0))
    assert bench_cnn.kernel_compile_times()["mount.probe_kernel"] > 0


@pytest.fixture(scope="module")
def train_anybeam():
    with _benchmarks_on_path():
        yield importlib.import_module("train_anybeam")


def test_the_recipe_is_the_parsers_default(bench_cv):
    """``train_anybeam.py`` starts from the pre-training of ``bench_cv.build_parser()``'s
    defaults: they must be the recipe's, so that it reuses the recipe's run."""
    args = bench_cv.build_parser().parse_args(["--threads", "2"])
    assert bench_cv._variant(args) == ""
    assert bench_cv._pretrain_dir(Path("o"), args, "L05+deconv") == \
        Path("o/models/L05+deconv/pretrain")


def _items():
    items = []
    for src, n in (("seq00", 2), ("ssc", 1), ("p3d", 1)):
        for i in range(n):
            for rings in (64, 32, 16):
                items.append({"name": f"{src}_{i}/{rings}", "source": src, "rings": rings})
    items.append({"name": "rellis", "source": "os1", "rings": 64})
    return items


def test_anybeam_settings_are_chosen_on_the_training_sources_only(train_anybeam):
    class Net:
        def __init__(self):
            self.seen = set()

        def f1(self, item, h, t):
            self.seen.add(item["source"])
            # the held-out source would prefer (0.3, 0.3); the training sources (0.15, 0.4)
            if item["source"] == "p3d":
                return 1.0 if (h, t) == (0.3, 0.3) else 0.0
            return 0.9 if (h, t) == (0.15, 0.4) else 0.8

    net = Net()
    (h, t), f = train_anybeam.choose_settings(net, _items(), ["seq00", "ssc", "os1"])
    assert (h, t) == (0.15, 0.4) and f == pytest.approx(0.9) and "p3d" not in net.seen

    class Flat:
        def f1(self, item, h, t):
            return 0.5

    # ties: the first of the grid (refinement off, threshold 0.5)
    assert train_anybeam.choose_settings(Flat(), _items(), ["os1"])[0] == \
        (train_anybeam.CV_HEIGHTS[0], train_anybeam.CV_THRESHOLDS[0])


def test_anybeam_cv_table_means(train_anybeam):
    items = _items()
    score = {"seq00": 0.9, "ssc": 0.8, "p3d": 0.7, "os1": 0.6}
    f1 = {it["name"]: score[it["source"]] - (0.1 if it["rings"] == 16 else 0.0)
          + (0.02 if it["name"] == "seq00_1/64" else 0.0) for it in items}
    text, table = train_anybeam.cv_table({"m": f1}, items)
    row = table["m"]
    assert row["folds"] == pytest.approx({"seq00": 0.91, "ssc": 0.8, "p3d": 0.7, "os1": 0.6})
    assert row["mean"] == pytest.approx((0.91 + 0.8 + 0.7 + 0.6) / 4)
    # the copies: the mean of the KITTI sources' means (seq00's two frames count once)
    assert row["copies"] == pytest.approx({32: 0.8, 16: 0.7})
    assert "| m | 0.9100 | 0.8000 | 0.7000 | 0.6000 | 0.7525 | 0.8000 | 0.7000 |" in text


def test_stream_times_every_call_after_a_sleep_with_the_policy_on_and_off(monkeypatch, capsys):
    """bench_cnn's stream part: every timed call (Patchwork++'s and the model's, alternating on
    the same frame) comes after a sleep that is not timed; the rows with the idle-gap policy
    off run with runtime.IDLE_GAP_S infinite, which is restored afterwards."""
    import types

    from pcground import runtime

    with _benchmarks_on_path():
        bench_cnn = importlib.import_module("bench_cnn")
    events = []
    fake_time = types.SimpleNamespace(sleep=lambda s: events.append(("sleep", s)),
                                      perf_counter=time.perf_counter)
    monkeypatch.setattr(bench_cnn, "time", fake_time)
    monkeypatch.setattr(bench_cnn, "pw_mask", lambda a: events.append(("pw", a)))

    class FakeSeg:
        backend, precision = "onnxruntime", "fp32"

        def __init__(self, model):
            self.model = model

        def segment(self, a):
            events.append(("seg", a, runtime.IDLE_GAP_S))

    monkeypatch.setattr(bench_cnn.pcground, "make_segmenter",
                        lambda method, model, device: FakeSeg(model))
    clouds = [types.SimpleNamespace(to_numpy=lambda k=k: f"frame{k}") for k in range(2)]
    gap = runtime.IDLE_GAP_S
    out = bench_cnn.stream(["m1", "m2"], clouds, 3, "test", gap_s=0.25)
    assert set(out) == {(m, p) for m in ("m1", "m2") for p in ("on", "off")}
    assert runtime.IDLE_GAP_S == gap
    calls = [e for e in events if e[0] != "sleep"]
    # per model and policy: warm-up + 3 rounds over 2 frames, each a (pw, seg) pair
    assert len(calls) == 2 * 2 * (1 + 3) * 2 * 2
    for i, e in enumerate(events):
        if e[0] != "sleep":
            assert events[i - 1] == ("sleep", 0.25)   # every call right after a sleep
    for p, s in zip(calls[::2], calls[1::2]):
        assert p[0] == "pw" and s[0] == "seg" and p[1] == s[1]
    gaps = [s[2] for s in calls[1::2]]
    half = len(gaps) // 2
    assert gaps[:half] == [gap] * half and gaps[half:] == [float("inf")] * half
    table = capsys.readouterr().out
    assert "| m1 (onnxruntime fp32) | on |" in table and "| m2 (onnxruntime fp32) | off |" in table


def test_encoding_memory_is_the_resident_growth_of_one_call(tmp_path, urban_scan):
    """bench_encoding's memory row: the resident set's growth during one encode +
    back-projection, in a child process whose allocator unmaps every large block when it is
    freed (tracemalloc misses the numba kernels' arrays). The peak covers the outputs that stay
    (the image, the index map and the values: over 8 bytes a point) and the temporaries that do
    not (azimuth positions and float64 ranges: 12 bytes a point, not all held at the peak)."""
    from pcground import io

    with _benchmarks_on_path():
        bench_encoding = importlib.import_module("bench_encoding")
    cloud = urban_scan[0]
    frame = tmp_path / "scan.bin"
    io.write_kitti_bin(frame, np.c_[cloud.xyz, cloud.intensity].astype(np.float32))
    peak, gone = bench_encoding.peak_memory_mb(frame)
    n_mib = len(cloud) / 2**20
    assert peak > gone > 8 * n_mib, (peak, gone, len(cloud))
    assert peak - gone > 8 * n_mib   # what stays: the index map and the values at least
    assert np.isnan(bench_encoding.peak_memory_mb(tmp_path / "missing.bin")).all()
