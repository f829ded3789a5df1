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
           "add_param_option", "add_sensor_option", "report_failures", "load_config",
           "add_config_option"]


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


def report_failures(failed: list[tuple[str, str]]) -> int:
    """The rule for folder runs: every frame that could be processed was; the ones that could
    not are listed (file and reason) on stderr and the exit code is 1."""
    import sys

    if not failed:
        return 0
    print(f"pcground: error: {len(failed)} frame(s) could not be processed:", file=sys.stderr)
    for path, reason in failed:
        print(f"  {path}: {reason}", file=sys.stderr)
    return 1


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


def add_config_option(s: argparse.ArgumentParser) -> None:
    """``--config FILE``: repeat a run from the config file it wrote."""
    s.add_argument("--config", "-c", default=None, metavar="FILE",
                   help="JSON or YAML run configuration (the config.json a run writes); "
                        "options given on the command line and -p win over it")


def load_config(path: str | None) -> dict[str, Any]:
    """A run configuration from JSON or YAML (``{}`` without a path).

    Raises
    ------
    CLIError
        Missing or unreadable file, not a mapping, YAML without PyYAML.
    """
    if not path:
        return {}
    from pathlib import Path

    p = Path(path)
    if not p.is_file():
        raise CLIError(f"--config {path}: no such file")
    text = p.read_text(encoding="utf-8", errors="replace")
    try:
        if p.suffix.lower() in (".yaml", ".yml"):
            try:
                import yaml
            except ImportError:
                raise CLIError(f"--config {path}: YAML needs PyYAML (pip install pyyaml); "
                               "or give the JSON file") from None
            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
    except CLIError:
        raise
    except Exception as err:  # json / yaml parse errors
        raise CLIError(f"--config {path}: not valid {p.suffix.lstrip('.') or 'JSON'}: "
                       f"{err}") from None
    if not isinstance(data, dict):
        raise CLIError(f"--config {path}: expected a mapping at the top, got "
                       f"{type(data).__name__}")
    return data


def merged_params(config: dict[str, Any], items: list[str] | None) -> dict[str, Any]:
    """A run's method parameters: the config file's ``params``, then ``-p`` on top."""
    base = config.get("params") or {}
    if not isinstance(base, dict):
        raise CLIError("--config: 'params' must be a mapping of parameter names to values")
    return {**base, **parse_params(items)}


def add_sensor_option(s: argparse.ArgumentParser, default: str | None = None) -> None:
    """``--sensor NAME``."""
    s.add_argument("--sensor", default=default, help="sensor profile"
                   + (f" (default {default})" if default else ""))
