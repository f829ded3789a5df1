import json
import warnings

import pytest

from pcground.reporting import METRIC_COLUMNS, Column, format_table, write_config, write_table


def test_format_table_markdown_and_csv():
    cols = (Column("method", "method", "", ""), *METRIC_COLUMNS, Column("n", "frames", "d", "d"))
    rows = [{"method": "a", "precision": 0.5, "recall": float("nan"), "f1": 1 / 3, "iou": None,
             "n": 3}]
    md, csv = format_table(rows, cols)
    assert md.splitlines()[0] == "| method | precision | recall | F1 | IoU | frames |"
    assert md.splitlines()[1] == "|---|---:|---:|---:|---:|---:|"
    assert md.splitlines()[2] == "| a | 0.5000 | - | 0.3333 | - | 3 |"
    assert csv.splitlines() == ["method,precision,recall,f1,iou,n",
                                "a,0.500000,nan,0.333333,nan,3"]


def test_write_table_and_config(tmp_path):
    text = write_table(tmp_path, [{"method": "x", "precision": 1.0}],
                       (Column("method", "method", "", ""), Column("precision", "P")),
                       preamble=["# title"])
    assert text.startswith("# title\n\n| method | P |")
    assert (tmp_path / "results.md").read_text() == text
    assert (tmp_path / "results.csv").read_text() == "method,precision\nx,1.000000\n"
    p = write_config(tmp_path, {"command": "test", "value": 3})
    cfg = json.loads(p.read_text())
    assert cfg["command"] == "test" and cfg["value"] == 3 and "pcground_version" in cfg


def test_moved_cli_names_warn_and_still_work():
    import pcground.cli as cli
    from pcground import io, labels, reporting

    with pytest.warns(DeprecationWarning, match="moved to pcground.io.frame_stem"):
        assert cli.frame_stem is io.frame_stem
    with pytest.warns(DeprecationWarning, match="pcground.reporting"):
        assert cli.write_config is reporting.write_config
    with pytest.warns(DeprecationWarning):
        assert cli.LABEL_GROUND == labels.LABEL_GROUND == 49
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert cli.CLIError  # not moved
    with pytest.raises(AttributeError):
        cli.no_such_name  # noqa: B018
