"""The ``evgrasp`` command: one dispatcher, one module per group of subcommands.

Each module in :data:`COMMANDS` exposes ``register(subparsers)``, which adds its subcommands
with ``set_defaults(func=...)``; ``func(args)`` returns an exit status. ``fit``, ``validate`` and
``test`` are handed whole to LightningCLI (:mod:`evgrasp.cli.train`). Every
:class:`~evgrasp.errors.EvgraspError` becomes one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from evgrasp import __version__
from evgrasp.errors import EvgraspError

#: subcommand name -> module under evgrasp.cli that registers it
COMMANDS: dict[str, str] = {
    "info": "io",
    "convert": "io",
    "encode": "encode",
    "show": "encode",
    "synth": "synth",
    "import": "importers",
    "predict": "inference",
    "export": "inference",
    "stream": "inference",
}
#: subcommands parsed by LightningCLI
LIGHTNING_COMMANDS = ("fit", "validate", "test")


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports a bad option in one line (and exit status 2), without the usage."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def fail(message: str, status: int = 2) -> int:
    """Print one error line and return the exit status."""
    print(f"evgrasp: error: {message}", file=sys.stderr)
    return status


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The argparse tree; with ``only`` just that subcommand's module is imported."""
    parser = OneLineParser(prog="evgrasp", description="Event-camera grasping toolkit.")
    parser.add_argument("--version", action="version", version=f"evgrasp {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    modules = [COMMANDS[only]] if only in COMMANDS else sorted(set(COMMANDS.values()))
    for name in modules:
        importlib.import_module(f"evgrasp.cli.{name}").register(sub)
    for name in LIGHTNING_COMMANDS:
        sub.add_parser(name, help=f"{name} a model (LightningCLI; see `evgrasp {name} --help`)",
                       add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        if argv and argv[0] in LIGHTNING_COMMANDS:
            from evgrasp.cli.train import run_lightning

            return run_lightning(argv)
        parser = build_parser(argv[0] if argv else None)
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help()
            return 2
        return int(args.func(args) or 0)
    except EvgraspError as exc:
        return fail(str(exc))
    except KeyboardInterrupt:
        print("evgrasp: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
