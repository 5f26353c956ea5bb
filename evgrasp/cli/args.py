"""Command-line pieces that several ``evgrasp`` subcommands share, defined once.

Imported by the subcommand modules only (after the command's start-up), never by
:mod:`evgrasp.cli` itself; it imports nothing heavy.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path


def add_command(subparsers: argparse._SubParsersAction, name: str,
                func: Callable[[argparse.Namespace], int], help: str,
                description: str | None = None) -> argparse.ArgumentParser:
    """A subcommand that runs ``func(args)`` (which returns the exit status)."""
    parser = subparsers.add_parser(name, help=help, description=description)
    parser.set_defaults(func=func)
    return parser


def add_paths(parser: argparse.ArgumentParser, *paths: tuple[str, ...]) -> None:
    """Positional path arguments, each ``(dest, METAVAR)`` or ``(dest, METAVAR, help)``."""
    for dest, metavar, *help in paths:
        parser.add_argument(dest, type=Path, metavar=metavar, help=help[0] if help else None)


def add_output_flags(parser: argparse.ArgumentParser, output: str | None = None, *,
                     force: str | None = None, quiet: str | None = None) -> None:
    """``--force`` (help: ``overwrite OUTPUT if it exists``, or ``force``) and, with ``quiet``
    (what it silences), ``--quiet``."""
    if output is not None or force is not None:
        parser.add_argument("--force", action="store_true",
                            help=force or f"overwrite {output} if it exists")
    if quiet is not None:
        add_quiet(parser, quiet)


def add_quiet(parser: argparse.ArgumentParser, silences: str) -> None:
    """``--quiet``; ``silences`` says what it turns off (``"no progress bar, no warnings"``)."""
    parser.add_argument("--quiet", action="store_true", help=silences)

