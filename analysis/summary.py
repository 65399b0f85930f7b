"""Across runs: a pandas table of the run catalogue, filtered by scenario, backend, status and date, and the
per-(scenario, law, backend) statistics of the key results (settle time, final angles, CoG of eqs. 1-2).

The catalogue (``emass.bench.catalogue``, SQLite) is opened read-only, so a summary can be taken while a run
is being written.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
from emass.bench.catalogue import Catalogue
from emass.bench.plan import parse_scenario

from .errors import ConfigError

COLUMNS = (
    "number",
    "run_id",
    "started_wall",
    "kind",
    "scenario",
    "law",
    "status",
    "reason",
    "backend",
    "port",
    "settle_time_s",
    "final_angle1_deg",
    "final_angle2_deg",
    "cog_x_m",
    "cog_y_m",
    "log_path",
)


@dataclass(frozen=True, slots=True)
class RunFilter:
    """Which catalogue rows a summary covers (None = any)."""

    scenario: int | None = None
    backend: str | None = None
    status: str | None = None
    since: dt.datetime | None = None
    until: dt.datetime | None = None

    @classmethod
    def parse(
        cls,
        scenario: str | None = None,
        backend: str | None = None,
        status: str | None = None,
        since: str | None = None,
        until: str | None = None,
    ) -> RunFilter:
        """From command-line text: scenario 1..4 / I..IV / neutral / custom, ISO dates (UTC)."""
        return cls(
            scenario=int(parse_scenario(scenario, "--scenario")) if scenario else None,
            backend=backend,
            status=status,
            since=_date(since, "--since"),
            until=_date(until, "--until", end_of_day=True),
        )


def _date(text: str | None, where: str, end_of_day: bool = False) -> dt.datetime | None:
    if not text:
        return None
    try:
        d = dt.datetime.fromisoformat(text)
    except ValueError:
        raise ConfigError(
            f"{where}: {text!r} is not an ISO date or time (e.g. 2026-12-12 or 2026-12-12T13:05)"
        ) from None
    if end_of_day and len(text) <= 10:
        d = d + dt.timedelta(days=1) - dt.timedelta(microseconds=1)
    return d if d.tzinfo else d.replace(tzinfo=dt.UTC)


def runs_table(catalogue: str | Path, flt: RunFilter | None = None) -> pd.DataFrame:
    """The catalogue's runs (oldest first) as a DataFrame, filtered by ``flt``."""
    cat = Catalogue(catalogue, readonly=True)
    try:
        rows = cat.list_runs()
    finally:
        cat.close()
    df = pd.DataFrame([{k: getattr(r, k) for k in COLUMNS} for r in rows], columns=list(COLUMNS))
    df["law_name"] = [((r.start or {}).get("scenario") or {}).get("law") for r in rows]
    df["started"] = pd.to_datetime(df["started_wall"], utc=True, errors="coerce")
    df = df.sort_values("number").reset_index(drop=True)
    f = flt or RunFilter()
    if f.scenario is not None:
        df = df[df["scenario"] == f.scenario]
    if f.backend:
        df = df[
            df["backend"].fillna("").str.lower().str.contains(f.backend.lower(), regex=False)
            | df["port"].fillna("").str.lower().str.startswith(f.backend.lower())
        ]
    if f.status:
        df = df[df["status"] == f.status]
    if f.since is not None:
        df = df[df["started"] >= pd.Timestamp(f.since)]
    if f.until is not None:
        df = df[df["started"] <= pd.Timestamp(f.until)]
    return df.reset_index(drop=True)


def group_summary(df: pd.DataFrame) -> pd.DataFrame:
    """Per (scenario, law, backend): runs, successes, settle time statistics, mean final angles and CoG."""
    if df.empty:
        return pd.DataFrame(
            columns=[
                "scenario",
                "law",
                "backend",
                "runs",
                "success",
                "success_rate",
                "settle_mean_s",
                "settle_std_s",
                "settle_min_s",
                "settle_max_s",
                "final_angle1_mean_deg",
                "final_angle2_mean_deg",
                "cog_x_mean_mm",
                "cog_y_mean_mm",
            ]
        )
    g = df.assign(
        ok=df["status"] == "success",
        law=df["law_name"].fillna("-"),
        backend=df["backend"].fillna("-"),
        scenario=df["scenario"].fillna(-1).astype(int),
    )
    out = (
        g.groupby(["scenario", "law", "backend"], dropna=False)
        .agg(
            runs=("run_id", "count"),
            success=("ok", "sum"),
            settle_mean_s=("settle_time_s", "mean"),
            settle_std_s=("settle_time_s", "std"),
            settle_min_s=("settle_time_s", "min"),
            settle_max_s=("settle_time_s", "max"),
            final_angle1_mean_deg=("final_angle1_deg", "mean"),
            final_angle2_mean_deg=("final_angle2_deg", "mean"),
            cog_x_mean_mm=("cog_x_m", "mean"),
            cog_y_mean_mm=("cog_y_m", "mean"),
        )
        .reset_index()
    )
    out["success_rate"] = out["success"] / out["runs"]
    out["cog_x_mean_mm"] *= 1e3
    out["cog_y_mean_mm"] *= 1e3
    return out
