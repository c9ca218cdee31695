"""The one parser of numbers and NAME=VALUE options that every command and file reader uses.

Each failure is an :class:`~jaxsusp.errors.InputError` that names what was being read, so the
CLI prints one line and exits with status 2.
"""

from __future__ import annotations

import math

from .errors import InputError


def parse_number(text, what: str, *, lo: float | None = None, hi: float | None = None,
                 positive: bool = False, integer: bool = False) -> float | int:
    """``text`` (a string or a number) as a finite float, or an int with ``integer=True``.

    ``lo``/``hi`` are inclusive bounds; ``positive`` asks for > 0.  Booleans are refused (JSON
    ``true`` is not a number here).
    """
    if isinstance(text, bool):
        raise InputError(f"{what}: {text!r} is not a number")
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise InputError(f"{what}: {text!r} is not a number") from None
    except OverflowError:  # an integer beyond float range (JSON and TOML allow any)
        v = math.inf
    if not math.isfinite(v):
        raise InputError(f"{what} must be finite, got {text}")
    if integer:
        if v != int(v):
            raise InputError(f"{what} must be an integer, got {text}")
        v = int(v)
    if positive and not v > 0:
        raise InputError(f"{what} must be > 0, got {text}")
    if lo is not None and v < lo:
        raise InputError(f"{what} must be >= {lo:g}, got {text}")
    if hi is not None and v > hi:
        raise InputError(f"{what} must be <= {hi:g}, got {text}")
    return v


def number_type(what: str, optional: bool = False, **bounds):
    """An argparse ``type=`` that parses with :func:`parse_number`; with ``optional`` the word
    ``none`` gives None (a limit switched off).  Errors keep their message (argparse would
    otherwise replace a ValueError's text with "invalid value") and exit 2 with one line."""
    import argparse

    def parse(text):
        if optional and str(text).strip().lower() == "none":
            return None
        try:
            return parse_number(text, what, **bounds)
        except InputError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    parse.__name__ = what  # argparse names the type in some messages
    return parse


def optional_number_type(what: str, **bounds):
    """:func:`number_type` with ``none`` allowed."""
    return number_type(what, optional=True, **bounds)


def parse_assignments(items, what: str = "--set", numeric: bool = True) -> dict:
    """``["NAME=VALUE", ...]`` → dict; values parsed as numbers unless ``numeric=False``."""
    out: dict = {}
    for item in items or []:
        name, sep, value = str(item).partition("=")
        name = name.strip()
        if not sep or not name:
            raise InputError(f"{what} expects NAME=VALUE, got {item!r}")
        out[name] = parse_number(value, f"{what} {name}") if numeric else value.strip()
    return out
