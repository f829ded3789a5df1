"""The ``pcground`` command line.

Subcommands (``pcground <command> --help`` for each), one module per group:

==============  ======================  ========================================================
command         module                  what
==============  ======================  ========================================================
``methods``     :mod:`.segment`         list registered methods with their parameters
``segment``     :mod:`.segment`         segment a file or a folder of frames, one label file each
``label``       :mod:`.segment`         heuristic labels (baselines combined, with abstention)
``demo``        :mod:`.demo`            simulate a scene, run every method, print a table
``simulate``    :mod:`.demo`            write simulated scans with SemanticKITTI ground truth
``warmup``      :mod:`.demo`            compile the numba kernels ahead (fill the cache)
``compare``     :mod:`.evaluate`        run methods over a labelled dataset: tables, PR plot
``eval``        :mod:`.evaluate`        score label files produced elsewhere
``show``        :mod:`.evaluate`        bird's-eye / range-image / 3-D pictures
``annotate``    :mod:`.annotate`        the paper's flood annotation tool, in the browser
``train``       :mod:`.cnn`             train one of the paper's CNNs
``export-onnx`` :mod:`.cnn`             export a CNN to ONNX
==============  ======================  ========================================================

The CLI imports the library; no library module imports the CLI. Heavy imports happen inside
the handlers, so ``pcground --help`` is instant. Every handler returns an exit code; errors map
to exit codes through :data:`pcground.cli._common.EXIT_CODES`; :func:`main` never calls
``sys.exit`` (``console_main`` does).
"""

from __future__ import annotations

import argparse
import logging
import sys
import warnings
from typing import Any

from .._version import __version__
from . import annotate, cnn, demo, evaluate, segment
from ._common import CLIError, exit_code

__all__ = ["main", "build_parser", "console_main", "CLIError"]

log = logging.getLogger("pcground")

_COMMAND_MODULES = (segment, annotate, demo, evaluate, cnn)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``pcground`` command."""
    p = argparse.ArgumentParser(prog="pcground", description=__doc__.split("\n")[0])
    p.add_argument("--version", action="version", version=f"pcground {__version__}")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for mod in _COMMAND_MODULES:
        mod.add_parsers(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the command line with ``argv``; return the exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, usage errors
        return int(exc.code or 0)
    logging.basicConfig(level=logging.WARNING - 10 * min(args.verbose, 2),
                        format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        # warnings logged while a progress bar runs print above it instead of through it
        from tqdm.contrib.logging import logging_redirect_tqdm

        with logging_redirect_tqdm():
            return int(args.func(args) or 0)
    except (Exception, KeyboardInterrupt) as err:
        code = exit_code(err)
        if code is None:
            raise
        if not isinstance(err, KeyboardInterrupt):
            print(f"pcground: error: {err}", file=sys.stderr)
        return code


def console_main() -> None:  # pragma: no cover - thin shell wrapper
    """Entry point of the ``pcground`` console script."""
    sys.exit(main())


# Names that lived here before the library got its own homes: kept for one release.
_MOVED = {
    "frame_stem": ("pcground.io", "frame_stem"),
    "write_config": ("pcground.reporting", "write_config"),
    "LABEL_GROUND": ("pcground.labels", "LABEL_GROUND"),
    "LABEL_NONGROUND": ("pcground.labels", "LABEL_NONGROUND"),
    "LABEL_INVALID": ("pcground.labels", "LABEL_INVALID"),
}


def __getattr__(name: str) -> Any:
    if name in _MOVED:
        import importlib

        module, attr = _MOVED[name]
        warnings.warn(f"pcground.cli.{name} moved to {module}.{attr}; the old name goes in the "
                      "next release", DeprecationWarning, stacklevel=2)
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
