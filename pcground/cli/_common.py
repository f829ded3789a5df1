"""What every command shares: the user-error type, the exception -> exit-code table,
``-p NAME=VALUE`` parsing and the common options.

Exit codes: 0 success; 1 the work failed (a malformed file, an I/O error); 2 a usage error
(:class:`CLIError`: bad arguments, unknown method or parameter, missing input); 130
interrupted.
"""

from __future__ import annotations

import argparse
import contextlib
import json
from collections.abc import Iterator
from typing import Any

__all__ = ["CLIError", "EXIT_CODES", "exit_code", "user_errors", "parse_params",
           "add_param_option", "add_sensor_option"]


class CLIError(Exception):
    """A user error reported as ``pcground: error: ...`` with exit code 2."""


#: Exception type -> exit code, the first match wins.
EXIT_CODES: tuple[tuple[type[BaseException], int], ...] = (
    (CLIError, 2),
    (KeyboardInterrupt, 130),
    (ValueError, 1),  # FormatError included
    (OSError, 1),  # FileNotFoundError, PermissionError ...
)


def exit_code(err: BaseException) -> int | None:
    """Exit code for ``err`` from :data:`EXIT_CODES`, or None (not a handled error)."""
    for cls, code in EXIT_CODES:
        if isinstance(err, cls):
            return code
    return None


@contextlib.contextmanager
def user_errors() -> Iterator[None]:
    """Report ValueError / FileNotFoundError raised while setting a command up (unknown method,
    bad parameter, missing input) as usage errors (exit code 2)."""
    try:
        yield
    except (ValueError, FileNotFoundError) as err:
        raise CLIError(str(err)) from None


def parse_params(items: list[str] | None) -> dict[str, Any]:
    """``["a=1", "b=x"]`` -> ``{"a": 1, "b": "x"}``: values are JSON where they parse."""
    params: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise CLIError(f"--param expects NAME=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        try:
            params[key] = json.loads(value)
        except json.JSONDecodeError:
            params[key] = value
    return params


def add_param_option(s: argparse.ArgumentParser) -> None:
    """``-p / --param NAME=VALUE`` (repeatable)."""
    s.add_argument("--param", "-p", action="append", metavar="NAME=VALUE",
                   help="method parameter (JSON value), repeatable")


def add_sensor_option(s: argparse.ArgumentParser, default: str | None = None) -> None:
    """``--sensor NAME``."""
    s.add_argument("--sensor", default=default, help="sensor profile"
                   + (f" (default {default})" if default else ""))
