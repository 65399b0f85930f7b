"""The result rows and their store: a Parquet dataset, one file per task, one row per point.

``DIR/sweep.json`` holds the spec (and its digest); ``DIR/points/part-<first>-<last>-<hash>.parquet`` one
task's rows. A file is written under a temporary name and renamed into place, so a reader sees a task's
points completely or not at all; its name depends only on the point ids it holds, so a task that runs
twice (its worker died after writing, the scheduler ran it again) replaces its own file with the same rows.
A rerun reads the point ids present and computes only the missing ones.
"""

from __future__ import annotations

import hashlib
import json
import os
import uuid
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
from emass.protocol.errors import ConfigError
from emass.sim_backend.physics.config import MechanismConfig

from .spec import Point, SweepSpec

STATUSES = ("settled", "not_settled", "abort", "fail", "invalid", "error")
"""settled: both magnets in the band for the settle window; not_settled: the run ended without; abort/fail:
the device or host ended the run (sim/emu); invalid: the parameters make no mechanism; error: the point
raised (message in ``error``)."""

RESULT_FIELDS: list[tuple[str, pa.DataType]] = [
    ("point_id", pa.int64()), ("scenario", pa.int8()), ("law", pa.string()), ("replicate", pa.int32()),
    ("seed", pa.int64()), ("backend", pa.string()), ("status", pa.string()),
    ("settle_time_s", pa.float64()), ("final_deg_1", pa.float64()), ("final_deg_2", pa.float64()),
    ("final_error_deg", pa.float64()), ("cog_x_m", pa.float64()), ("cog_y_m", pa.float64()),
    ("cog_shift_m", pa.float64()), ("overshoot_deg", pa.float64()), ("contacts", pa.int64()),
    ("peak_current_a", pa.float64()), ("energy_j", pa.float64()), ("peak_coil_temp_c", pa.float64()),
    ("mechanism_mass_kg", pa.float64()), ("faults", pa.string()), ("error", pa.string()),
    ("wall_s", pa.float64()),
]


def mechanism_mass_kg(cfg: MechanismConfig) -> float:
    """The mass the mechanism adds to the UAV: both magnets, coils and tube."""
    return 2.0 * cfg.masses.magnet_mass_kg + cfg.masses.coils_and_tube_mass_kg


def empty_row(spec: SweepSpec, p: Point) -> dict[str, Any]:
    row: dict[str, Any] = {name: None for name, _ in RESULT_FIELDS}
    row.update(point_id=p.point_id, scenario=p.scenario, law=p.law, replicate=p.replicate, seed=p.seed,
               backend=spec.backend, faults="", error="")
    for name in spec.parameters:
        row[name] = p.params.get(name)
    return row


def schema(spec: SweepSpec) -> pa.Schema:
    """Fixed result columns, then one column per swept key (named ``section.key``)."""
    fields = [pa.field(n, t) for n, t in RESULT_FIELDS]
    for name in spec.parameters:
        fields.append(pa.field(name, _param_type(spec, name)))
    return pa.schema(fields)


def _param_type(spec: SweepSpec, name: str) -> pa.DataType:
    values = list(spec.grid.get(name, ()))
    if name in spec.random:
        return pa.int64() if spec.random[name].integer else pa.float64()
    if all(isinstance(v, str) for v in values):
        return pa.string()
    if all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        return pa.int64()
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
        return pa.float64()
    return pa.string()


def _cell(v: Any, t: pa.DataType) -> Any:
    if v is None:
        return None
    if pa.types.is_string(t) and not isinstance(v, str):
        return json.dumps(list(v)) if isinstance(v, tuple | list) else str(v)
    return v


def part_name(ids: list[int]) -> str:
    digest = hashlib.sha256(",".join(map(str, sorted(ids))).encode()).hexdigest()[:10]
    return f"part-{min(ids):09d}-{max(ids):09d}-{digest}.parquet"


def write_part(out_dir: Path, spec: SweepSpec, ids: list[int], rows: list[dict[str, Any]]) -> Path:
    """Write one task's rows atomically (temporary file, fsync, rename); returns the final path."""
    sch = schema(spec)
    got = sorted(r["point_id"] for r in rows)
    if got != sorted(ids):
        raise RuntimeError(f"task rows do not match its point ids ({len(got)} rows for {len(ids)} ids)")
    cols = {}
    for f in sch:
        values = [r.get(f.name) for r in rows]
        if pa.types.is_string(f.type) and not all(v is None or isinstance(v, str) for v in values):
            values = [_cell(v, f.type) for v in values]
        cols[f.name] = values
    table = pa.table(cols, schema=sch)
    pdir = Path(out_dir) / "points"
    pdir.mkdir(parents=True, exist_ok=True)
    final = pdir / part_name(ids)
    tmp = pdir / f".tmp-{uuid.uuid4().hex}.parquet"
    pq.write_table(table, tmp)
    with open(tmp, "rb") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, final)
    return final


def part_files(out_dir: Path) -> list[Path]:
    pdir = Path(out_dir) / "points"
    return sorted(pdir.glob("part-*.parquet")) if pdir.is_dir() else []


def done_ids(out_dir: Path) -> set[int]:
    """Point ids present in the dataset (their task's file completely written)."""
    done: set[int] = set()
    for f in part_files(out_dir):
        done.update(pq.read_table(f, columns=["point_id"]).column(0).to_pylist())
    return done


def read_results(out_dir: Path) -> Any:
    """The whole dataset as a pandas DataFrame, ordered by point id."""
    import pandas as pd

    files = part_files(out_dir)
    if not files:
        return pd.DataFrame(columns=[n for n, _ in RESULT_FIELDS])
    df = pd.concat([pq.read_table(f).to_pandas() for f in files], ignore_index=True)
    return df.sort_values("point_id").reset_index(drop=True)


def open_store(out_dir: Path, spec: SweepSpec) -> None:
    """Create DIR with its ``sweep.json``, or check that DIR holds a sweep of the same spec."""
    out_dir = Path(out_dir)
    meta = out_dir / "sweep.json"
    if meta.exists():
        old = json.loads(meta.read_text())
        if old.get("digest") != spec.digest():
            raise ConfigError(f"{out_dir} holds a sweep of another spec (digest {old.get('digest')}, "
                              f"this spec "
                              f"{spec.digest()}): give another --out to start a new sweep")
        return
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = meta.with_name(".sweep.json.tmp")
    tmp.write_text(json.dumps({"digest": spec.digest(), "n_points": spec.n_points, "spec": spec.as_dict()},
                              indent=1, default=list) + "\n")
    os.replace(tmp, meta)


def load_store_spec(out_dir: Path) -> SweepSpec:
    meta = Path(out_dir) / "sweep.json"
    if not meta.exists():
        raise ConfigError(f"{out_dir} is not a sweep directory (no sweep.json)")
    return SweepSpec.from_dict(json.loads(meta.read_text())["spec"])
