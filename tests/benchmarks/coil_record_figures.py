"""The coil record's link use and losses (SPEC 3.2.1-3.2.2), measured on the real firmware in the emulator.

``measure()`` runs the four malfunctions with the improved law on emu:// (the AVR binary in simavr, lockstep
with the physics) at 115200 baud (the default build) and at 9600 baud (the same sources built with
``EMASS_USB_BAUD=9600``, as an HC-05 set to 9600 would be), and reports per baud:

* ``coil_record_worst_bytes_s_<baud>``: the most wire bytes of COIL_RECORD frames the firmware produced in
  any 100 ms window (each record counted when its last change was made: what the link must carry to keep
  up), as bytes per second, and ``coil_record_worst_link_pct_<baud>`` its share of the link's baud / 10
  bytes per second (8N1); above 100 % the records wait in the firmware's buffer for the link;
* ``coil_record_dropped_changes_<baud>``: output changes the emulator saw on the coil pins that no received
  COIL_RECORD holds (lost on the link, or not recorded by the firmware: its ``lost`` count);
* the output changes, their worst rate (changes in any 100 ms, per second), the record frames and bytes.

Run directly to print them (``--out FILE`` writes them alone).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

from emass.protocol.messages import (
    Arm,
    CoilRecord,
    ControlLaw,
    Hello,
    RunScenario,
    ScenarioState,
    ScenarioStatus,
)
from emass.sim_backend.emu.board import AVR_FREQUENCY_HZ, REPO_ROOT
from emass.sim_backend.emu.host import ProtocolHost
from emass.sim_backend.emu.pinmap import DEFAULT_PINMAP
from emass.sim_backend.emu.transport import DEFAULT_ELF, EmuTransport

BAUDS = (115200, 9600)
WINDOW_S = 0.1
SCENARIOS = (1, 2, 3, 4)
GROUP_S = 30e-6
"""Pin changes closer than this are one output change (the firmware writes the coil ports one after the
other)."""


def elf_for(baud: int, elf: Path) -> Path:
    """The firmware at ``baud`` on UART0: the default build, or the same sources built with that rate."""
    if baud == 115200:
        return elf
    build = REPO_ROOT / "build" / f"bench-fw{baud}"
    subprocess.run(["make", "-s", "-C", str(REPO_ROOT / "firmware_arduino"), f"BUILD={build}",
                    f"EXTRA_FLAGS=-DEMASS_USB_BAUD={baud}", "all"], check=True, stdout=subprocess.DEVNULL)
    return build / "emass_fw.elf"


def _worst_window(times_s: list[float], sizes: list[int]) -> float:
    """Most of ``sizes`` summed over any WINDOW_S, per second."""
    best, j, acc = 0, 0, 0
    for i, t in enumerate(times_s):
        acc += sizes[i]
        while times_s[j] < t - WINDOW_S:
            acc -= sizes[j]
            j += 1
        best = max(best, acc)
    return best / WINDOW_S


def run_scenario(elf: Path, scenario: int, baud: int, seed: int = 1) -> dict[str, Any]:
    """One scenario with the improved law; the output changes on the pins and the records the host got."""
    url = f"emu://?elf={elf}&pinmap={DEFAULT_PINMAP}&step_us=200&seed={seed}"
    with EmuTransport(url) as link:
        host = ProtocolHost(link)
        host.run_for(0.05)
        host.command(Hello(), timeout_s=1.0, retries=4)
        host.command(Arm(), timeout_s=1.0, retries=4)
        host.command(RunScenario(scenario=scenario, law=ControlLaw.IMPROVED), timeout_s=1.0, retries=4)
        end = link.clock.monotonic() + 8.0
        done_at = None
        while link.clock.monotonic() < end:
            host.run_for(0.1)
            if done_at is None and any(m.state not in (ScenarioState.RUNNING, ScenarioState.IDLE)
                                       for _, m in host.messages(ScenarioStatus)):
                done_at = link.clock.monotonic()
            # after the end, until the record has gone out (at 9600 it waits for the link)
            if done_at is not None and link.clock.monotonic() > done_at + (4.0 if baud < 100000 else 0.5):
                break
        pins = sorted(e.cycle / AVR_FREQUENCY_HZ for e in link.cosim.coil_events)
    changes: list[float] = []
    for t in pins:
        if not changes or t - changes[-1] > GROUP_S:
            changes.append(t)
    rec_t: list[float] = []
    rec_bytes: list[int] = []
    indices: list[int] = []
    lost = 0
    for _t, f in host.log:
        if isinstance(f.message, CoilRecord):
            tr = f.message.transitions()
            rec_t.append(tr[-1].device_time_us / 1e6)  # (no wrap within a benchmark run)
            rec_bytes.append(len(f.raw))
            indices += [x.index for x in tr]
            lost = f.message.lost
    order = sorted(range(len(rec_t)), key=rec_t.__getitem__)
    rec_t, rec_bytes = [rec_t[i] for i in order], [rec_bytes[i] for i in order]
    gaps = sum((b - a - 1) % 65536 for a, b in zip(indices, indices[1:], strict=False))
    return {"changes": len(changes), "recorded": len(indices), "record_lost": lost, "index_gaps": gaps,
            "frames": len(rec_t), "bytes": sum(rec_bytes), "worst_bytes_s": _worst_window(rec_t, rec_bytes),
            "worst_changes_s": _worst_window(changes, [1] * len(changes)),
            "settled": done_at is not None}


def measure(elf: Path | None = None) -> dict[str, Any]:
    elf = Path(elf or DEFAULT_ELF)
    out: dict[str, Any] = {}
    details: dict[str, Any] = {}
    for baud in BAUDS:
        e = elf_for(baud, elf)
        runs = {s: run_scenario(e, s, baud) for s in SCENARIOS}
        details[str(baud)] = runs
        worst = max(r["worst_bytes_s"] for r in runs.values())
        out[f"coil_record_worst_bytes_s_{baud}"] = round(worst, 1)
        out[f"coil_record_worst_link_pct_{baud}"] = round(100.0 * worst / (baud / 10), 1)
        out[f"coil_record_dropped_changes_{baud}"] = sum(max(0, r["changes"] - r["recorded"])
                                                         for r in runs.values())
        # the changes missing from the records the host received (its index gaps; the device's lost count
        # is the part it could not record)
        out[f"coil_record_lost_{baud}"] = sum(r["index_gaps"] for r in runs.values())
        out[f"coil_record_device_lost_{baud}"] = sum(r["record_lost"] for r in runs.values())
    out["coil_record_worst_changes_s"] = round(max(r["worst_changes_s"] for d in details.values()
                                                   for r in d.values()), 1)
    out["coil_record_details"] = details
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--elf", type=Path, default=DEFAULT_ELF)
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    figures = measure(args.elf)
    print(json.dumps(figures, indent=1))
    if args.out:
        args.out.write_text(json.dumps(figures, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
