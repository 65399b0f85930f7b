"""The real firmware binary in the loop: simavr co-simulation with the physics.

* :mod:`.board` - the ``emass_emu`` process: an emulated ATmega2560 stepped by cycle;
* :mod:`.pinmap` - which pins are coils and gates, read from the firmware's pin map;
* :mod:`.cosim` - the board and the physics Plant in lockstep;
* :mod:`.transport` - the ``emu://`` transport scheme.
"""

from __future__ import annotations

OPENER = "emass.sim_backend.emu.transport:open_emu_transport"


def register() -> bool:
    """Add ``emu://`` to :mod:`emass.protocol.transport`'s scheme registry; False if that module is absent.

    The package's ``emass.transports`` entry point (pyproject.toml) names the same opener, so nothing needs
    to call this; importing this package loads neither the transport registry nor the emulator.
    """
    try:
        from emass.protocol.transport import register_scheme
    except ImportError:
        return False
    register_scheme("emu", OPENER)
    return True
