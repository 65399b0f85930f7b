"""``emass sim ...``: the simulation commands, contributed by the physics and the simulated-driver modules."""

from __future__ import annotations

import argparse
import importlib

# Modules that define `register_sim_commands(sim_subparsers)`.
_SIM_COMMAND_MODULES = ["emass.sim_backend.physics.cli", "emass.sim_backend.serve"]


def register(subparsers: argparse._SubParsersAction) -> None:
    sim = subparsers.add_parser(
        "sim",
        help="physics simulation and the simulated coil driver",
        description="Physics simulation of the mechanism and the simulated coil driver.",
    )
    sim_sub = sim.add_subparsers(dest="sim_command", metavar="SIM_COMMAND")
    sim.set_defaults(func=lambda args: sim.print_help() or 0)
    for name in _SIM_COMMAND_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue
            raise
        mod.register_sim_commands(sim_sub)
