"""``emass design``: the lightest mechanism configurations of a swept space that reach a CoG shift in time.

For a UAV of total mass M_uav (mechanism included) the CoG shift a mechanism gives is its magnets' first
moment over M_uav (eqs. 1-2): a sweep point's shift times that point's own total mass (2 m + M), divided by
M_uav. A point qualifies when it settled within ``--time-s``, its shift on the UAV is at least
``--shift-mm``, its magnet circle fits within the arm (``geometry.radius_m`` <= ``--arm-m``) and, where the
sweep recorded coil temperatures (``[physics] electrical = true``, or the sim/emu backends), its hottest
coil stays below the config's ``thermal.max_coil_temperature_c`` by ``--min-margin-c``. The qualifying
points are ranked by the mass the mechanism adds (magnets, coils and tube), lightest first; the worst
case over scenarios is taken per configuration (a configuration must reach the shift in every scenario
the sweep ran), and over the keys named with ``--worst-over`` (conditions such as friction or link loss).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from emass.protocol.errors import ConfigError

from .results import load_store_spec, read_results


@dataclass
class Candidate:
    """One configuration (a sweep point's parameters and law, worst case over its scenarios)."""

    mechanism_mass_kg: float
    settle_time_s: float
    shift_mm: float
    coil_temp_margin_c: float | None
    law: str
    params: dict[str, Any]
    point_ids: list[int]

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def design(dirs: list[Path], total_mass_kg: float, arm_m: float, shift_mm: float, time_s: float,
           min_margin_c: float = 0.0, top: int = 10,
           worst_over: tuple[str, ...] = ()) -> tuple[list[Candidate], dict[str, int]]:
    """The lightest qualifying configurations of the sweeps in ``dirs`` and counts of what was filtered.
    ``worst_over``: swept keys that are conditions, not design choices (friction, link loss...): a
    configuration must qualify at every value of them (as for the scenarios)."""
    import pandas as pd

    if total_mass_kg <= 0 or arm_m <= 0 or shift_mm <= 0 or time_s <= 0:
        raise ConfigError("design: --total-mass, --arm-m, --shift-mm and --time-s must be > 0")
    frames = []
    for d in dirs:
        spec = load_store_spec(d)
        df = read_results(d)
        cfg = spec.config()
        unknown = sorted(set(worst_over) - set(spec.parameters))
        if unknown:
            raise ConfigError(f"design: --worst-over {', '.join(unknown)}: not swept in {d} "
                              f"(swept: {', '.join(spec.parameters) or 'nothing'})")
        chosen = [p for p in spec.parameters if p not in worst_over]
        df["_params"] = [tuple((p, r[p]) for p in chosen) for r in df.to_dict("records")]
        if "geometry.radius_m" not in df:
            df["geometry.radius_m"] = cfg.geometry.radius_m
        if "masses.non_moving_mass_kg" not in df:
            df["masses.non_moving_mass_kg"] = cfg.masses.non_moving_mass_kg
        if "masses.magnet_mass_kg" not in df:
            df["masses.magnet_mass_kg"] = cfg.masses.magnet_mass_kg
        if "thermal.max_coil_temperature_c" not in df:
            df["thermal.max_coil_temperature_c"] = cfg.thermal.max_coil_temperature_c
        df["_dir"] = str(d)
        frames.append(df)
    df = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()
    counts = {"points": len(df)}
    if not len(df):
        return [], counts
    own_total = 2.0 * df["masses.magnet_mass_kg"] + df["masses.non_moving_mass_kg"]
    df["_shift_mm"] = df["cog_shift_m"] * own_total / total_mass_kg * 1e3
    df["_margin"] = df["thermal.max_coil_temperature_c"] - df["peak_coil_temp_c"]
    df["_ok"] = ((df["status"] == "settled") & (df["settle_time_s"] <= time_s) & (df["_shift_mm"] >= shift_mm)
                 & (df["geometry.radius_m"] <= arm_m) & ~(df["_margin"] < min_margin_c))
    out: list[Candidate] = []
    for (_d, law, params), g in df.groupby(["_dir", "law", "_params"], sort=False):
        if not g["_ok"].all():
            continue
        margin = g["_margin"].min()
        out.append(Candidate(float(g["mechanism_mass_kg"].max()), float(g["settle_time_s"].max()),
                             float(g["_shift_mm"].min()), None if np.isnan(margin) else float(margin), law,
                             {k: _plain(v) for k, v in params}, [int(x) for x in g["point_id"]]))
    counts.update(configurations=int(df.groupby(["_dir", "law", "_params"]).ngroups), qualifying=len(out),
                  settled=int((df["status"] == "settled").sum()))
    out.sort(key=lambda c: (c.mechanism_mass_kg, c.settle_time_s, -(c.coil_temp_margin_c or 0.0)))
    return out[:top], counts


def _plain(v: Any) -> Any:
    return v.item() if hasattr(v, "item") else v
