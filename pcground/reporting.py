"""What a run writes beside its outputs: the effective configuration and result tables.

:func:`write_config` records a run (``config.json``); :func:`format_table` /
:func:`write_table` are the one results-table writer (Markdown for people, CSV for programs)
used by ``compare``, ``demo`` and ``eval``.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ._version import __version__
from .io import atomic_write_text

__all__ = ["write_config", "Column", "format_table", "write_table", "METRIC_COLUMNS"]


def write_config(out: str | Path, payload: Mapping[str, Any], name: str = "config.json") -> Path:
    """Write the effective configuration of a run next to its outputs (atomically), with the
    pcground version and the time it was written."""
    payload = {"pcground_version": __version__,
               "written": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **payload}
    return atomic_write_text(Path(out) / name, json.dumps(payload, indent=2, default=str) + "\n")


@dataclass(frozen=True)
class Column:
    """One column of a results table.

    Attributes
    ----------
    key : str
        Key of the row mappings; also the CSV header.
    title : str
        Markdown header.
    md : str
        Format spec in Markdown (numbers; NaN / None print as ``-``).
    csv : str
        Format spec in CSV (NaN prints as ``nan``).
    """

    key: str
    title: str
    md: str = ".4f"
    csv: str = ".6f"


#: The metric columns every table shares, in this order.
METRIC_COLUMNS = (
    Column("precision", "precision"), Column("recall", "recall"), Column("f1", "F1"),
    Column("iou", "IoU"),
)


def _cell(v: Any, spec: str, missing: str) -> str:
    if v is None:
        return missing
    if isinstance(v, str):
        return v
    if isinstance(v, float) and not math.isfinite(v):
        return missing
    return format(v, spec) if spec else str(v)


def format_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[Column],
                 ) -> tuple[str, str]:
    """(Markdown, CSV) of ``rows``; a text column (the first, typically) uses spec ``""``."""
    md = ["| " + " | ".join(c.title for c in columns) + " |",
          "|" + "|".join("---" if not c.md else "---:" for c in columns) + "|"]
    csv = [",".join(c.key for c in columns)]
    for r in rows:
        md.append("| " + " | ".join(_cell(r.get(c.key), c.md, "-") for c in columns) + " |")
        csv.append(",".join(_cell(r.get(c.key), c.csv, "nan") for c in columns))
    return "\n".join(md) + "\n", "\n".join(csv) + "\n"


def write_table(out: str | Path, rows: Sequence[Mapping[str, Any]], columns: Sequence[Column],
                *, preamble: Sequence[str] = (), stem: str = "results") -> str:
    """Write ``<stem>.md`` (``preamble`` lines, then the table) and ``<stem>.csv`` into
    ``out`` atomically; return the Markdown text."""
    md, csv = format_table(rows, columns)
    text = ("\n".join(preamble) + "\n\n" if preamble else "") + md
    out = Path(out)
    atomic_write_text(out / f"{stem}.md", text)
    atomic_write_text(out / f"{stem}.csv", csv)
    return text
