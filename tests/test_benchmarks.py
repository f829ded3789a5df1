"""The benchmark scripts' own bookkeeping (benchmarks/bench_cv.py): which recipe variant a run
is, where its runs are cached and which grid point it installs. The scripts' figures come from
running them (docs/); these tests keep their caches from handing out the wrong runs."""

import argparse
import importlib
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture(scope="module")
def bench_cv():
    sys.path.insert(0, str(BENCH))
    try:
        yield importlib.import_module("bench_cv")
    finally:
        sys.path.remove(str(BENCH))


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
    assert bench_cv._variant(_args(bench_cv, labeller="patchworkpp",
                                   range_weight=1.0)) == "rw1-lab-patchworkpp"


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


def test_grid_ties_go_to_the_documented_side(bench_cv):
    grid = bench_cv._grid((0, 0.2), (0.5, 0.3), ((0, 0.04), (30, 0.04)), (0.0, 0.5))
    assert len(grid) == 16
    fits = dict.fromkeys(grid, 0.9)
    # everything tied: the larger threshold, the smaller height, the veto off, no gain
    assert bench_cv._best(grid, fits) == (0, 0.5, 0, 0.04, 0.0)
    fits[(0.2, 0.3, 30, 0.04, 0.5)] = 0.95
    assert bench_cv._best(grid, fits) == (0.2, 0.3, 30, 0.04, 0.5)


def test_the_nested_choice_of_the_fine_tuning_length(bench_cv):
    """benchmarks/cv_nested_steps.py: the best inner mean wins, ties go to the recipe's
    length, then to the shorter one; its runs live beside bench_cv's."""
    nested = importlib.import_module("cv_nested_steps")
    recipe = bench_cv.FINETUNE_STEPS
    assert nested.pick_steps({150: 0.97, recipe: 0.96}) == 150
    assert nested.pick_steps({150: 0.96, recipe: 0.96, 600: 0.96}) == recipe
    assert nested.pick_steps({150: 0.95, 600: 0.95}) == 150
    args = nested._args(Path("/x"), 150, None)
    assert bench_cv._models_dir(Path("/x"), args) == Path("/x/models-ft150")
    assert bench_cv._pretrain_dir(Path("/x"), args, "L05+deconv") == \
        Path("/x/models/L05+deconv/pretrain")
