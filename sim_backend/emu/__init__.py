"""The real firmware binary in the loop: simavr co-simulation with the physics.

* :mod:`.board` - the ``emass_emu`` process: an emulated ATmega2560 stepped by cycle;
* :mod:`.pinmap` - which pins are coils and gates, read from the firmware's pin map;
* :mod:`.cosim` - the board and the physics Plant in lockstep;
* :mod:`.transport` - the ``emu://`` transport scheme.
"""

from __future__ import annotations


def register() -> bool:
    """Add ``emu://`` to :mod:`emass.protocol.transport`'s scheme registry; False if that module is absent."""
    try:
        from emass.protocol.transport import register_scheme
    except ImportError:
        return False
    from .transport import open_emu_transport

    register_scheme("emu", open_emu_transport)
    return True


register()
