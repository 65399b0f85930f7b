"""Backends "sim" and "emu": each point one scenario through the protocol, as ``emass run`` does it.

A point is a fresh :class:`~emass.bench.session.Session` (handshake, arm, the scenario, the result, disarm)
on ``sim://`` (the firmware core on this machine against the physics ``Plant``) or ``emu://`` (the AVR
binary in simavr), on the virtual clock, seeded with the point's seed (the plant's sensor noise and the
link's impairments). Swept physics keys go to the device as a config file (``config=``), ``link.*`` keys
into the URL. The plant's hottest coil is read at the end of the run (``peak_coil_temp_c``: the thermal time
constant is minutes, a run seconds); the plant keeps no record of its currents, so ``peak_current_a`` and
``energy_j`` stay empty on these backends. A point whose session fails (no handshake over a lossy link, a
lost link) is a row with status ``fail`` and the reason.
"""

from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path
from typing import Any

from emass.protocol.errors import EmassError
from emass.sim_backend.physics.config import SCENARIOS

from .results import empty_row, mechanism_mass_kg
from .spec import Point, SweepSpec

ELF = Path(__file__).resolve().parents[1] / "firmware_arduino" / "build" / "emass_fw.elf"


def point_url(spec: SweepSpec, p: Point, config_path: str | None) -> str:
    link = {k[5:]: (int(v) if k == "link.baud" else v) for k, v in p.params.items() if k.startswith("link.")}
    q = {"clock": "virtual", "seed": p.seed, **link}
    if config_path:
        q["config"] = config_path
    query = "&".join(f"{k}={v}" for k, v in q.items())
    if spec.backend == "sim":
        return f"sim://?{query}"
    return f"emu://?elf={ELF}&{query}"


def _plant(transport: Any) -> Any:
    dev = getattr(transport, "device", None)
    if dev is not None and hasattr(dev, "plant"):
        return dev.plant
    cosim = getattr(transport, "cosim", None)
    return getattr(cosim, "plant", None)


def run_point(spec: SweepSpec, p: Point, work_dir: Path) -> dict[str, Any]:
    """One point through the bench session (module docstring)."""
    from emass.analysis.fit import config_toml
    from emass.bench.plan import parse_law
    from emass.bench.session import Session, SessionConfig
    from emass.protocol.messages import fault_codes

    from .physics import _fast_config, _is_model_key

    row = empty_row(spec, p)
    t0 = time.perf_counter()
    cfg = spec.config()
    model_keys = {k: v for k, v in p.params.items() if _is_model_key(k)}
    try:
        if model_keys:
            cfg = cfg.replace(**model_keys)
        cfg = _fast_config(cfg, p.params)
    except Exception as exc:  # noqa: BLE001 - a bad combination is a row, not a failed sweep
        row.update(status="invalid", error=str(exc)[:500])
        return row
    row["mechanism_mass_kg"] = mechanism_mass_kg(cfg)
    config_path = None
    if p.params.keys() - {k for k in p.params if k.startswith("link.")} or spec.config_path:
        path = work_dir / f"point-{p.point_id}.toml"
        path.write_text(config_toml(cfg))
        config_path = str(path)
    law_id = None if p.law == "default" else parse_law(p.law, "law")
    s = Session(SessionConfig(port=point_url(spec, p, config_path), data_dir=work_dir, save_rrd=False,
                              install_signal_handlers=False))
    try:
        s.open()
        plant = _plant(s.transport)
        run_id = s.start_scenario(p.scenario, law_id)
        res = s.wait_for_run(run_id, timeout_s=spec.duration_s)
        faults = [getattr(c, "name", str(c)) for c in fault_codes(s.device_faults)]
        if plant is not None:
            row["peak_coil_temp_c"] = float(max(plant.coil_temperature_c))
    except EmassError as exc:  # the session could not run the point (handshake, link): a failed point
        row.update(status="fail", error=f"{type(exc).__name__}: {exc}"[:500], wall_s=time.perf_counter() - t0)
        return row
    except Exception as exc:  # noqa: BLE001 - recorded in the row
        row.update(status="error", error=f"{type(exc).__name__}: {exc}"[:500],
                   wall_s=time.perf_counter() - t0)
        return row
    finally:
        try:
            s.close()
        except Exception:  # noqa: BLE001 - closing a broken session
            pass
    status = "settled" if res.status == "success" else res.status
    if res.result and res.result not in ("OK", "SETTLED") and "FAULT" in res.result:
        faults.append(res.result)
    row.update(status=status, error="" if res.status == "success" else res.reason[:500],
               settle_time_s=res.settle_time_s, faults=",".join(faults), wall_s=time.perf_counter() - t0)
    if res.final_angles_deg is not None:
        a, b = res.final_angles_deg
        target = SCENARIOS[p.scenario].targets_deg
        row.update(final_deg_1=a, final_deg_2=b, final_error_deg=max(
            abs((x - t + 180.0) % 360.0 - 180.0) for x, t in zip((a, b), target, strict=True)))
    if res.cog_m is not None:
        row.update(cog_x_m=res.cog_m[0], cog_y_m=res.cog_m[1], cog_shift_m=math.hypot(*res.cog_m))
    return row


def run_points(spec: SweepSpec, pts: list[Point]) -> list[dict[str, Any]]:
    """Rows of the given points, one session each."""
    with tempfile.TemporaryDirectory(prefix="emass-sweep-") as tmp:
        return [run_point(spec, p, Path(tmp)) for p in pts]
