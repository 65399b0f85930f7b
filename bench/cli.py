"""The ``emass`` command line: one entry point, subcommands registered by each part of the product.

Each subcommand lives in the module of the part it belongs to and registers itself through
``register(subparsers)``; this module only wires them together, so ``emass --help`` lists what exists.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from emass.protocol.errors import EmassError

from emass import __version__

# (module, attribute): modules that define `register(subparsers)`. Missing modules are skipped so that a
# partial checkout still runs; an import *error* inside an existing module is reported, not hidden.
SUBCOMMAND_MODULES: list[str] = [
    "emass.protocol.cli",
    "emass.sim_backend.cli",
    "emass.bench.commands",
    "emass.bench.mavlink_cli",
    "emass.bench.flash",
    "emass.sim_backend.emu.cli",
    "emass.analysis.cli",
    "emass.sweep.cli",
]


class CliError(Exception):
    """A user-facing error: printed as ``emass: error: ...`` with exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="emass",
        description="E-MASS Bench: drive, simulate, log and analyse the electromagnetic CoG-shifting "
        "mechanism of Kondratiuk et al. (32 coils, two 40 g magnets, optical gates).",
    )
    parser.add_argument("--version", action="version", version=f"emass {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMAND_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue
            raise
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        rc = args.func(args)
    except BrokenPipeError:
        # the reader of our output went away (`emass runs list | head`): not an error of ours to report
        _silence_stdout()
        return 128 + 13  # as a process killed by SIGPIPE
    except CliError as exc:
        print(f"emass: error: {exc}", file=sys.stderr)
        return 2
    except EmassError as exc:
        # Every project error names what was wrong; the user gets that, not a traceback.
        print(f"emass: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("emass: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


def _silence_stdout() -> None:
    """Point stdout at /dev/null so that the interpreter's final flush does not fail again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):
        pass


if __name__ == "__main__":
    raise SystemExit(main())
