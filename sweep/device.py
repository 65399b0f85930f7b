"""Backends "sim" and "emu": each point one scenario through the protocol, as ``emass run`` does it.

A point is a fresh :class:`~emass.bench.session.Session` (handshake, arm, the scenario, the result, disarm)
on ``sim://`` (the firmware core on this machine against the physics ``Plant``) or ``emu://`` (the AVR
binary in simavr), on the virtual clock, seeded with the point's seed (the plant's sensor noise and the
link's impairments). Swept physics keys go to the device as a config file (``config=``), ``link.*`` keys
into the URL. The plant's coil currents are watched (peak current, Joule energy at the nominal resistance)
and its coil temperatures read at the end of the run.
"""

from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path
from typing import Any

from emass.sim_backend.physics.config import SCENARIOS

from .results import empty_row, mechanism_mass_kg
from .spec import Point, SweepSpec

ELF = Path(__file__).resolve().parents[1] / "firmware_arduino" / "build" / "emass_fw.elf"


def point_url(spec: SweepSpec, p: Point, config_path: str | None) -> str:
    link = {k[5:]: v for k, v in p.params.items() if k.startswith("link.")}
    q = {"clock": "virtual", "seed": p.seed, **link}
    if config_path:
        q["config"] = config_path
    query = "&".join(f"{k}={v}" for k, v in q.items())
    if spec.backend == "sim":
        return f"sim://?{query}"
    return f"emu://?elf={ELF}&{query}"


class _CurrentWatch:
    """Wraps a Plant's ``set_coil_currents`` (on the instance) to integrate I^2 R and the peak |I|."""

    def __init__(self, plant: Any, r_ohm: float) -> None:
        self.plant, self.r, self.peak, self.energy = plant, r_ohm, 0.0, 0.0
        self.t_last = plant.time_s
        self.i2 = 0.0
        self._orig = plant.set_coil_currents
        plant.set_coil_currents = self._set

    def _close(self) -> None:
        t = self.plant.time_s
        self.energy += self.i2 * self.r * max(0.0, t - self.t_last)
        self.t_last = t

    def _set(self, currents: Any) -> Any:
        self._close()
        out = self._orig(currents)
        vals = [float(x) for x in self.plant.coil_currents_a]
        self.i2 = sum(x * x for x in vals)
        self.peak = max(self.peak, max((abs(x) for x in vals), default=0.0))
        return out

    def finish(self) -> tuple[float, float]:
        self._close()
        return self.peak, self.energy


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
    from emass.sim_backend.physics.forces import coil_resistance_ohm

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
        watch = _CurrentWatch(plant, coil_resistance_ohm(cfg.geometry, cfg.drive.copper_resistivity_ohm_m)) \
            if plant is not None else None
        run_id = s.start_scenario(p.scenario, law_id)
        res = s.wait_for_run(run_id, timeout_s=spec.duration_s)
        faults = [getattr(c, "name", str(c)) for c in fault_codes(s.device_faults)]
        if watch is not None:
            row["peak_current_a"], row["energy_j"] = watch.finish()
            row["peak_coil_temp_c"] = float(max(plant.coil_temperature_c))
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
