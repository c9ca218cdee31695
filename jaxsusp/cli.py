"""The ``jaxsusp`` console script.

Sub-commands are plugins registered under the entry-point group ``jaxsusp.commands``
(see pyproject.toml): each is a function ``register(subparsers)`` that adds a parser and sets
``func`` to a callable ``func(args) -> int``.  That keeps the core free of imports from the
``search`` package while one console script serves both.

Errors in input (:class:`~jaxsusp.errors.InputError`, or a malformed command line) print one
line on stderr and exit with status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from importlib.metadata import entry_points

from .errors import InputError


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors and exit status 2."""

    def error(self, message: str):  # noqa: D102 - argparse API
        raise InputError(f"{message} (see '{self.prog} --help')")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The console script's parser.  With ``only``, just that sub-command's plugin is loaded:
    ``jaxsusp simulate`` then imports neither the LMI stack nor the search's libraries."""
    parser = _Parser(prog="jaxsusp", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", parser_class=_Parser, metavar="COMMAND")
    sub.required = True
    eps = sorted(entry_points(group="jaxsusp.commands"), key=lambda e: e.name)
    if only is not None and any(ep.name == only for ep in eps):
        eps = [ep for ep in eps if ep.name == only]
    for ep in eps:
        ep.load()(sub)
    return parser


def _command_name(argv: list[str]) -> str | None:
    """The sub-command named on the command line (its first non-option word), if any."""
    return next((a for a in argv if not a.startswith("-")), None)


def emit(result: dict, as_json: bool, text: str | None = None) -> None:
    """Print ``result`` as one JSON object, or ``text`` (default: key = value lines)."""
    if as_json:
        from .io import json_default

        print(json.dumps(result, allow_nan=False, default=json_default))
    else:
        print(text if text is not None else "\n".join(f"{k} = {v}" for k, v in result.items()))


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = build_parser(_command_name(argv)).parse_args(argv)
        from .config import configure

        configure()
        return int(args.func(args) or 0)
    except InputError as e:
        print(f"jaxsusp: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("jaxsusp: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
