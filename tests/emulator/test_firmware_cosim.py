"""End to end through the co-simulation with the real firmware: a coil the host switches on pulls its
magnet in the physics, the magnet crosses real gate beams, the firmware's gate-based estimate follows."""

from __future__ import annotations

from pathlib import Path

from emass.protocol.messages import Arm, GateEvent, Hello, MagnetState, SetCoil
from emass.sim_backend.emu.host import ProtocolHost
from emass.sim_backend.emu.transport import EmuTransport


def test_coil_9_pulls_magnet_1_and_the_firmware_estimate_follows(firmware: tuple[Path, Path]) -> None:
    elf, pinmap = firmware
    with EmuTransport(f"emu://?elf={elf}&pinmap={pinmap}&step_us=200") as link:
        host = ProtocolHost(link)
        host.run_for(0.05)
        assert host.command(Hello()).acked
        assert host.command(Arm()).acked
        host.run_for(0.3)
        rest = host.messages(MagnetState)[-1][1]
        assert (rest.angle1_cdeg, rest.angle2_cdeg) == (9000, 27000)  # parked at 90 / 270 deg (Section 3.3)
        # coil index 9 is centred at 9 * 11.25 = 101.25 deg, next to magnet 1 at 90 deg
        assert host.command(SetCoil(coil=9, current_ma=5000, max_on_ms=1500)).acked
        host.run_for(2.0)
        true1, true2 = (float(a) for a in link.cosim.plant.angles_deg)
        assert abs(true1 - 101.25) < 1.0 and true2 == 270.0
        est = host.messages(MagnetState)[-1][1]
        assert abs(est.angle1_cdeg / 100 - true1) < 1.0
        # magnet 1 crossed the beam of gate 8 (95.625 deg) on its way
        gates = {m.gate for _t, m in host.messages(GateEvent)}
        assert 8 in gates
