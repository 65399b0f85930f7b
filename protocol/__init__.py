"""emass.protocol: the host <-> coil-driver wire protocol (protocol/SPEC.md).

Modules: ``errors`` (the EmassError hierarchy), ``messages`` (dataclasses, enums, parameter and scenario
tables), ``frames`` (COBS + CRC framing, the streaming Decoder, loss tracking), ``transport`` (links by
URL), ``clock`` (wall and lockstep clocks), ``cli`` (``emass protocol ...``).
"""
