"""``emass sweep report DIR``: an HTML page of a sweep (one file, plots inline as PNG).

* Outcomes: points by status; failure rates (status other than ``settled``) by scenario, by law, by each
  swept link impairment, and by their combinations.
* Pareto front of the settled points of each scenario: repositioning (settle) time, CoG shift, and, where
  the sweep has them, peak current, energy, peak coil temperature and the mechanism's added mass; all
  minimised except the CoG shift. The front's points are listed and drawn over the cloud (settle time
  against CoG shift).
* Sensitivity of the settle time to each swept numeric parameter: Spearman's rank correlation over the
  settled points, the standardised linear regression coefficient (all parameters together), and the
  median settle time and failure rate per quantile bin of the parameter (plotted).
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from .results import load_store_spec as _load_spec
from .results import read_results

MAX_FRONT_CANDIDATES = 100_000
"""The Pareto front is searched among at most this many settled points (those with the shortest settle
times: a point of the front is rarely slow)."""

OBJECTIVES = (("settle_time_s", "min", "settle time (s)"), ("cog_shift_m", "max", "CoG shift (m)"),
              ("peak_current_a", "min", "peak current (A)"), ("energy_j", "min", "energy (J)"),
              ("peak_coil_temp_c", "min", "peak coil temperature (C)"),
              ("mechanism_mass_kg", "min", "mechanism mass (kg)"))


def pareto_mask(values: np.ndarray) -> np.ndarray:
    """Rows of ``values`` (n x k, every column minimised) that no other row dominates."""
    n = len(values)
    if n == 0:
        return np.zeros(0, dtype=bool)
    order = np.lexsort(values.T[::-1])  # by the first column, ties by the next...
    front: list[int] = []
    fv = np.empty((0, values.shape[1]))
    for i in order:
        v = values[i]
        if len(front) and np.any(np.all(fv <= v, axis=1) & np.any(fv < v, axis=1)):
            continue
        if len(front) and np.any(np.all(fv == v, axis=1)):
            continue  # a duplicate of a front point: keep one
        front.append(int(i))
        fv = np.vstack([fv, v])
    mask = np.zeros(n, dtype=bool)
    mask[front] = True
    return mask


def failure_table(df: Any, by: str | list[str]) -> list[tuple[Any, ...]]:
    """(value(s), points, failed, failure rate) for each value of column(s) ``by``."""
    out = []
    for value, g in df.groupby(by, dropna=False, sort=True):
        failed = int((g["status"] != "settled").sum())
        key = value if isinstance(by, list) else (value[0] if isinstance(value, tuple) else value,)
        out.append((*(key if isinstance(key, tuple) else (key,)), len(g), failed, failed / len(g)))
    return out


def _spearman(x: np.ndarray, y: np.ndarray) -> float | None:
    from scipy.stats import spearmanr

    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return None
    return float(spearmanr(x, y).statistic)


def sensitivity(df: Any, params: list[str]) -> list[dict[str, Any]]:
    """Per numeric parameter: Spearman rho with the settle time, standardised regression coefficient."""
    ok = df[df["status"] == "settled"]
    numeric = [p for p in params if p in df and np.issubdtype(df[p].dtype, np.number) and df[p].nunique() > 1]
    rows = []
    beta: dict[str, float] = {}
    if len(ok) > len(numeric) + 2 and numeric:
        x = ok[numeric].to_numpy(dtype=float)
        y = ok["settle_time_s"].to_numpy(dtype=float)
        sx, sy = x.std(axis=0), y.std()
        if sy > 0 and np.all(sx > 0):
            z = (x - x.mean(axis=0)) / sx
            coef, *_ = np.linalg.lstsq(np.column_stack([z, np.ones(len(z))]), (y - y.mean()) / sy, rcond=None)
            beta = dict(zip(numeric, coef[:-1].tolist(), strict=True))
    for p in numeric:
        rho = _spearman(ok[p].to_numpy(dtype=float), ok["settle_time_s"].to_numpy(dtype=float)) \
            if len(ok) else None
        rows.append({"parameter": p, "spearman_rho": rho, "std_coefficient": beta.get(p)})
    rows.sort(key=lambda r: -abs(r["spearman_rho"] or 0.0))
    return rows


def _mpl() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    _mpl().close(fig)
    return "<img src='data:image/png;base64," + base64.b64encode(buf.getvalue()).decode() + "'>"


def _fmt(v: Any) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return html.escape(str(v))


def _table(header: list[str], rows: list[list[Any]]) -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in header)
    body = "".join("<tr>" + "".join(f"<td>{_fmt(v)}</td>" for v in r) + "</tr>" for r in rows)
    return f"<table><tr>{h}</tr>{body}</table>"


def analyse(out_dir: Path) -> dict[str, Any]:
    """The report's figures as data (also written as ``report.json``)."""
    spec = _load_spec(out_dir)
    df = read_results(out_dir)
    params = list(spec.parameters)
    res: dict[str, Any] = {"points": len(df), "expected_points": spec.n_points, "backend": spec.backend,
                           "statuses": df["status"].value_counts().to_dict() if len(df) else {}}
    links = [p for p in params if p.startswith("link.")]
    res["failure_by_combination"] = failure_table(df, ["scenario", "law", *links]) if len(df) else []
    res["failure_by"] = {col: failure_table(df, col) for col in ["scenario", "law"]
                         + [p for p in params if p.startswith("link.")] if len(df)}
    ok = df[df["status"] == "settled"]
    objs = [(c, d, label) for c, d, label in OBJECTIVES if c in ok and ok[c].notna().all() and len(ok)
            and ok[c].nunique() > 0]
    front_idx: list[int] = []
    for _scenario, group in (ok.groupby("scenario") if len(ok) and objs else []):
        # per scenario: a malfunction is not a design choice, its points are not alternatives to another's
        cand = group.nsmallest(MAX_FRONT_CANDIDATES, "settle_time_s") \
            if len(group) > MAX_FRONT_CANDIDATES else group
        vals = np.column_stack([cand[c].to_numpy(dtype=float) * (1 if d == "min" else -1)
                                for c, d, _ in objs])
        front_idx += cand.index[pareto_mask(vals)].tolist()
    res["objectives"] = [c for c, _, _ in objs]
    front = df.loc[front_idx].sort_values(["scenario", "settle_time_s"]) if front_idx else df.iloc[0:0]
    res["pareto_front"] = json.loads(front[["point_id", "scenario", "law", *res["objectives"], *params]]
                                     .to_json(orient="records")) if len(front) else []
    res["sensitivity"] = sensitivity(df, params) if len(df) else []
    res["_df"], res["_front"], res["_params"] = df, front, params
    return res


def write_report(out_dir: Path, path: Path | None = None) -> Path:
    """Write DIR/report.html (and report.json); returns the HTML path."""
    out_dir = Path(out_dir)
    path = path or out_dir / "report.html"
    a = analyse(out_dir)
    df, front, params = a.pop("_df"), a.pop("_front"), a.pop("_params")
    parts = [f"<h1>Sweep {html.escape(out_dir.name)}</h1>",
             f"<p>backend <b>{a['backend']}</b>; {a['points']} of {a['expected_points']} points in the "
             "dataset; "
             + ", ".join(f"{k} {v}" for k, v in sorted(a["statuses"].items())) + "</p>"]
    parts.append("<h2>Failure rates</h2><p>failed = any status other than settled</p>")
    for col, rows in a["failure_by"].items():
        parts.append(f"<h3>by {html.escape(col)}</h3>"
                     + _table([col, "points", "failed", "failure rate"], [list(r) for r in rows]))
    if a["failure_by_combination"]:
        links = [p for p in params if p.startswith("link.")]
        parts.append("<h3>by scenario, law" + "".join(f", {html.escape(x)}" for x in links) + "</h3>"
                     + _table(["scenario", "law", *links, "points", "failed", "failure rate"],
                              [list(r) for r in a["failure_by_combination"]]))
    parts.append("<h2>Pareto front</h2>")
    if a["objectives"]:
        obj_text = ", ".join(f"{label} ({'max' if d == 'max' else 'min'})" for c, d, label in OBJECTIVES
                             if c in a["objectives"])
        parts.append(f"<p>per scenario; objectives: {html.escape(obj_text)}; {len(front)} points on the "
                     "fronts</p>")
        plt = _mpl()
        ok = df[df["status"] == "settled"]
        fig, ax = plt.subplots(figsize=(7, 4.5))
        ax.scatter(ok["cog_shift_m"] * 1e3, ok["settle_time_s"], s=4, alpha=0.3, label="settled points")
        ax.scatter(front["cog_shift_m"] * 1e3, front["settle_time_s"], s=18, c="#d62728",
                   label="Pareto front")
        ax.set_xlabel("CoG shift (mm)")
        ax.set_ylabel("settle time (s)")
        ax.legend()
        ax.grid(alpha=0.3)
        parts.append(_png(fig))
        cols = ["point_id", "scenario", "law", *a["objectives"], *params]
        shown = front.head(50)
        parts.append(_table(cols, shown[cols].values.tolist()))
        if len(front) > 50:
            parts.append(f"<p>... {len(front) - 50} more in report.json</p>")
    else:
        parts.append("<p>no settled point</p>")
    parts.append("<h2>Sensitivity of the settle time</h2>")
    if a["sensitivity"]:
        parts.append(_table(["parameter", "Spearman rho", "standardised coefficient"],
                            [[r["parameter"], r["spearman_rho"], r["std_coefficient"]]
                             for r in a["sensitivity"]]))
        plt = _mpl()
        sens = [r["parameter"] for r in a["sensitivity"]]
        fig, axes = plt.subplots(len(sens), 2, figsize=(9, 2.4 * len(sens)), squeeze=False)
        for row, p in zip(axes, sens, strict=True):
            bins = _bins(df, p)
            row[0].plot([b[0] for b in bins], [b[1] for b in bins], "o-")
            row[0].set_ylabel("median settle (s)")
            row[1].plot([b[0] for b in bins], [b[2] for b in bins], "o-", color="#d62728")
            row[1].set_ylabel("failure rate")
            for axx in row:
                axx.set_xlabel(p)
                axx.grid(alpha=0.3)
        fig.tight_layout()
        parts.append(_png(fig))
    else:
        parts.append("<p>no numeric parameter varies</p>")
    style = ("<style>body{font-family:sans-serif;margin:2em;max-width:1100px}table{border-collapse:collapse;"
             "margin:0.5em 0}td,th{border:1px solid #ccc;padding:2px 6px;font-size:90%}</style>")
    path.write_text("<!doctype html><html><head><meta charset='utf-8'><title>sweep report</title>" + style
                    + "</head><body>" + "\n".join(parts) + "</body></html>\n")
    (path.with_suffix(".json")).write_text(json.dumps(a, indent=1, default=_json_default) + "\n")
    return path


def _bins(df: Any, p: str, n: int = 8) -> list[tuple[float, float | None, float]]:
    """(bin centre, median settle time of the settled points, failure rate) per quantile bin of ``p``."""
    x = df[p].astype(float)
    edges = np.unique(np.quantile(x, np.linspace(0, 1, n + 1)))
    out = []
    if len(edges) < 2:
        return out
    idx = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, len(edges) - 2)
    for k in range(len(edges) - 1):
        g = df[idx == k]
        if not len(g):
            continue
        settled = g[g["status"] == "settled"]["settle_time_s"]
        out.append((float(g[p].astype(float).mean()), float(settled.median()) if len(settled) else None,
                    float((g["status"] != "settled").mean())))
    return out


def _json_default(v: Any) -> Any:
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v)
    return str(v)
