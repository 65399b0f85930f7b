"""The ``emass`` command line: one entry point, subcommands registered by each part of the product.

Each subcommand lives in the module of the part it belongs to and registers itself through
``register(subparsers)``; this module only wires them together, so ``emass --help`` lists what exists.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import signal
import sys
import threading

from emass.protocol.errors import EmassError, UsageError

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
    "emass.flight.cli",
]


# The top-level commands of the modules above, in their order, with their one-line help: `emass --help`
# lists them and `emass COMMAND ...` imports only COMMAND's module (importing every part costs more than
# the interpreter's start). A module not named here is imported for every command, as before; a test
# (tests/bench/test_startup.py) checks this table against what the modules register.
COMMANDS: dict[str, tuple[str, str]] = {
    "protocol": ("emass.protocol.cli", "decode captures, listen to a link, encode messages"),
    "sim": ("emass.sim_backend.cli", "physics simulation and the simulated coil driver"),
    "devices": ("emass.bench.commands", "list serial ports and simulated backends"),
    "run": ("emass.bench.commands", "run one malfunction scenario"),
    "step": ("emass.bench.commands", "step one magnet by N coils"),
    "coil": ("emass.bench.commands", "energise one coil (manual jog, with limits)"),
    "monitor": ("emass.bench.commands", "show and log the live streams"),
    "plan": ("emass.bench.commands", "run a TOML test plan (each scenario step becomes a run)"),
    "runs": ("emass.bench.commands", "the run catalogue: list, show"),
    "log": ("emass.bench.commands", "run logs: verify, recover, export"),
    "replay": ("emass.bench.commands", "replay a run through the live view or to a port"),
    "mavlink": (
        "emass.bench.mavlink_cli",
        "MAVLink fault trigger: a motor failure on the vehicle's network starts its scenario",
    ),
    "flash": (
        "emass.bench.flash",
        "write the coil-driver firmware to an Arduino Mega 2560 (avrdude, stk500v2 bootloader)",
    ),
    "emu": ("emass.sim_backend.emu.cli", "the firmware binary in the simavr emulator, with the physics"),
    "analyze": (
        "emass.analysis.cli",
        "compare runs with their re-simulation: metrics.json, HTML report, .rrd",
    ),
    "fit": (
        "emass.analysis.cli",
        "identify friction, damping, force scale, gate latency, pendulum from runs",
    ),
    "summary": ("emass.analysis.cli", "summary table across runs from the catalogue"),
    "sweep": ("emass.sweep.cli", "run a parameter sweep / Monte Carlo on Dask (or: sweep report DIR)"),
    "design": ("emass.sweep.cli", "the lightest swept mechanism that reaches a CoG shift in time"),
    "flight": ("emass.flight.cli", "the S500 on three rotors: trim against the CoG shift, flight model"),
}


CliError = UsageError
"""A user-facing error (emass.protocol.errors.UsageError): ``emass: error: ...``, exit status 2."""


def build_parser(argv: list[str] | None = None, *, lazy: bool = False) -> argparse.ArgumentParser:
    """The ``emass`` parser with every part's commands. ``lazy``: only the module of the command ``argv``
    names (none for ``emass --help``) is imported; the other commands of :data:`COMMANDS` are listed with
    their help but have no options (enough to print the top-level help or to parse the chosen command)."""
    parser = argparse.ArgumentParser(
        prog="emass",
        description="E-MASS Bench: drive, simulate, log and analyse the electromagnetic CoG-shifting "
        "mechanism of Kondratiuk et al. (32 coils, two 40 g magnets, optical gates).",
    )
    parser.add_argument("--version", action="version", version=f"emass {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    chosen = _command_named(sys.argv[1:] if argv is None else argv) if lazy else None
    for name in SUBCOMMAND_MODULES:
        listed = [cmd for cmd, (module, _) in COMMANDS.items() if module == name]
        if lazy and listed and chosen not in listed:
            if importlib.util.find_spec(name) is not None:  # a partial checkout lists what it has
                for cmd in listed:
                    sub.add_parser(cmd, help=COMMANDS[cmd][1], add_help=False)
            continue
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue
            raise
        mod.register(sub)
    return parser


def _command_named(argv: list[str]) -> str | None:
    """The command in ``argv``: its first word that is not an option (the top-level options take no value)."""
    return next((a for a in argv if not a.startswith("-")), None)


def _exit_on_sigterm(signum: int, _frame: object) -> None:
    raise SystemExit(128 + signum)


def main(argv: list[str] | None = None) -> int:
    # SIGTERM exits through the normal unwinding (what is open gets closed, a session's coils off) from the
    # start; a session installs its own handler while it runs
    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGTERM) in (
        signal.SIG_DFL,
        None,
    ):
        signal.signal(signal.SIGTERM, _exit_on_sigterm)
    parser = build_parser(argv, lazy=True)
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
