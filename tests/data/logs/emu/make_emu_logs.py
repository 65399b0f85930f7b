#!/usr/bin/env python3
"""Record the example log of the emulated firmware that the analysis tests replay, with the emulator's truth.

    make firmware && .venv/bin/python tests/data/logs/emu/make_emu_logs.py [--elf PATH]

One real session: ``emass run 1 --law improved`` against ``emu://?clock=virtual`` (the flashed AVR binary
in simavr, lockstep with the physics plant, default.toml), so the log is what a bench would record from
that board. Beside each ``NAME.emlog`` the script writes ``NAME.truth.json``, what only the emulator knows:

* ``pin_changes``: every coil output change as (AVR time s, coil, sign: 0 off, +1/-1 on) from the
  co-simulation's pin record (``CoSimulation.coil_events``);
* ``plant_edges``: every gate edge the plant put on an input pin, (AVR time s, gate, blocked);
* ``firmware``: the ELF's sha256 and the build hash its HELLO_REPLY reported.

The analysis never reads the truth file; the tests use it to tell the physics model apart from what the
log's COIL_STATE timestamps say (tests/analysis/test_emu.py). The run's outcome depends on the firmware
build (its settling was being reworked when this was recorded): it is stored in MANIFEST.json, and the
tests do not depend on it.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[3]
DEFAULT_ELF = REPO / "firmware_arduino" / "build" / "emass_fw.elf"
EXAMPLES = [("scenario1_improved_emu.emlog", "1", "improved")]


def record(
    name: str, scenario: str, law: str, elf: Path, timeout_s: float, out_dir: Path = HERE
) -> dict[str, Any]:
    """Run the scenario on the emulated board; write NAME.emlog and NAME.truth.json into ``out_dir``."""
    import emass.sim_backend.emu  # noqa: F401 - registers emu://
    from emass.bench.cli import main
    from emass.protocol import transport as tr
    from emass.sim_backend.emu.transport import open_emu_transport

    opened: list[Any] = []
    edges: list[tuple[float, int, bool]] = []

    def factory(url: str, **options: Any) -> Any:
        t = open_emu_transport(url, **options)
        opened.append(t)
        cs = t.cosim
        advance = cs.plant.advance
        f_hz = t.board.frequency_hz

        def recording_advance(dt_s: float) -> list[Any]:
            out = advance(dt_s)
            origin = cs._plant_origin_cycle / f_hz  # the plant's time 0 on the AVR clock
            edges.extend((origin + e.t_s, int(e.gate), bool(e.blocked)) for e in out)
            return out

        cs.plant.advance = recording_advance
        return t

    tr.register_scheme("emu", factory)
    with tempfile.TemporaryDirectory() as tmp:
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            rc = main(["run", scenario, "--law", law, "--port", f"emu://?clock=virtual&elf={elf}",
                       "--data-dir", tmp, "--no-rrd", "--json", "--timeout", str(timeout_s)])
        result = json.loads(buf.getvalue())
        if rc not in (0, 1):
            raise SystemExit(f"emass run failed (exit {rc}): {result}")
        shutil.copyfile(result["log"], out_dir / name)
    from emass.analysis.runlog import load_runs

    hello = (load_runs(out_dir / name)[0].start.get("device") or {})
    t = opened[-1]
    f_hz = t.board.frequency_hz
    truth = {
        "firmware": {"elf_sha256": hashlib.sha256(elf.read_bytes()).hexdigest(),
                     "hello_build_hash": hello.get("build_hash")},
        "pin_changes": [(e.cycle / f_hz, e.coil, e.sign) for e in t.cosim.coil_events],
        "plant_edges": edges,
    }
    (out_dir / name).with_suffix(".truth.json").write_text(json.dumps(truth))
    return {"status": result["status"], "reason": result.get("reason"), "settle_time_s":
            result.get("settle_time_s"), "final_angles_deg": result.get("final_angles_deg"),
            "scenario": scenario, "law": law, "pin_changes": len(truth["pin_changes"]),
            "plant_edges": len(edges), "elf_sha256": truth["firmware"]["elf_sha256"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--elf", type=Path, default=DEFAULT_ELF, help="firmware ELF (default: make firmware's)")
    ap.add_argument("--timeout", type=float, default=8.0, help="host-side run limit, s (default 8)")
    args = ap.parse_args()
    if not args.elf.is_file():
        print(f"{args.elf} does not exist: run `make firmware` first", file=sys.stderr)
        return 2
    manifest = {name: record(name, sc, law, args.elf.resolve(), args.timeout) for name, sc, law in EXAMPLES}
    (HERE / "MANIFEST.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    print(json.dumps(manifest, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
