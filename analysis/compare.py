"""Compare a logged run with its re-simulation: gate events aligned by device time and gate sequence, metrics.

Alignment. Both sides are on the device clock (the re-simulation replays the device's own COIL_STATE
times), so no clock fitting is needed. Gate events are matched per (gate, direction) in time order, one to
one, by a monotone greedy walk: a measured and a predicted edge of the same gate and direction pair up when
they are within ``match_window_s`` of each other; otherwise the earlier one is left unmatched (a *missing*
edge when it was measured only, an *extra* one when only predicted). Because the walk is monotone per gate,
one missed passage does not shift every later pairing, which matching by occurrence number would do.

Metrics (``compare_run`` -> :class:`RunComparison`, ``as_dict`` for metrics.json):

* gate event time error (predicted - measured) statistics, overall and per gate; gates seen vs predicted;
* final angles (device estimate at the run's end, and the replay's true angles) and their difference;
* settle times by three rules, each for measured and simulated (:func:`settle_metrics`): the device's
  (SPEC §3.3: both magnets within SETTLE_TOL_DEG of their targets for SETTLE_TIME_S; measured = the
  device's report) on the replay's true angles, the same on what the gates show of them (the device's
  view: what its report can be compared with), and the last entry into the band within the run window (the
  physics simulation's last-exit rule, which also asks for 1 s in band after it);
* the CoG trajectory (eqs. 1-2) from the device's gate-based estimates vs the replay, RMS and max in mm;
* the tilt: measured vs predicted, with the constant IMU bias / tare estimated as the mean difference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from emass.sim_backend.physics.geometry import cog_xy

from .resim import ANCHOR_TOL_DEG, SimTrace
from .runlog import RunLog

DEVICE_LOOP_S = 0.001
"""The coil driver's control-loop period (simulated driver and firmware): the resolution of its decisions."""
DEFAULT_MATCH_WINDOW_S = 0.02
"""A predicted edge more than this from every measured one of its gate and direction is unmatched."""


@dataclass
class EdgeMatch:
    """Pairing of measured and predicted gate edges (indices into the run's and the trace's arrays)."""

    measured: np.ndarray
    predicted: np.ndarray
    missing: np.ndarray
    """Measured edges with no predicted partner."""
    extra: np.ndarray
    """Predicted edges with no measured partner."""

    def errors_s(self, run: RunLog, trace: SimTrace) -> np.ndarray:
        return trace.edge_t_s[self.predicted] - run.gate_t_s[self.measured]


def match_edges(
    meas_t: np.ndarray,
    meas_gate: np.ndarray,
    meas_blocked: np.ndarray,
    pred_t: np.ndarray,
    pred_gate: np.ndarray,
    pred_blocked: np.ndarray,
    window_s: float = DEFAULT_MATCH_WINDOW_S,
) -> EdgeMatch:
    """Pair edges per (gate, direction), monotone in time, within ``window_s`` (module docstring)."""
    mi: list[int] = []
    pi: list[int] = []
    missing: list[int] = []
    extra: list[int] = []
    mkey = meas_gate.astype(np.int64) * 2 + meas_blocked.astype(np.int64)
    pkey = pred_gate.astype(np.int64) * 2 + pred_blocked.astype(np.int64)
    m_order = np.lexsort((meas_t, mkey))
    p_order = np.lexsort((pred_t, pkey))
    mk, pk = mkey[m_order], pkey[p_order]
    keys = np.union1d(mk, pk)
    m_lo = np.searchsorted(mk, keys, "left")
    m_hi = np.searchsorted(mk, keys, "right")
    p_lo = np.searchsorted(pk, keys, "left")
    p_hi = np.searchsorted(pk, keys, "right")
    for a0, a1, b0, b1 in zip(m_lo, m_hi, p_lo, p_hi, strict=True):
        ms = m_order[a0:a1]
        ps = p_order[b0:b1]
        i = j = 0
        while i < len(ms) and j < len(ps):
            d = pred_t[ps[j]] - meas_t[ms[i]]
            if abs(d) <= window_s:
                mi.append(int(ms[i]))
                pi.append(int(ps[j]))
                i += 1
                j += 1
            elif d < 0:
                extra.append(int(ps[j]))
                j += 1
            else:
                missing.append(int(ms[i]))
                i += 1
        missing.extend(int(x) for x in ms[i:])
        extra.extend(int(x) for x in ps[j:])
    return EdgeMatch(
        np.array(mi, int), np.array(pi, int), np.array(sorted(missing), int), np.array(sorted(extra), int)
    )


def _stats_ms(err_s: np.ndarray) -> dict[str, float | int | None]:
    if len(err_s) == 0:
        return {
            "n": 0,
            "mean_ms": None,
            "std_ms": None,
            "rms_ms": None,
            "p95_abs_ms": None,
            "max_abs_ms": None,
        }
    e = err_s * 1e3
    return {
        "n": int(len(e)),
        "mean_ms": float(e.mean()),
        "std_ms": float(e.std()),
        "rms_ms": float(np.sqrt(np.mean(e * e))),
        "p95_abs_ms": float(np.percentile(np.abs(e), 95)),
        "max_abs_ms": float(np.abs(e).max()),
    }


def settle_time_s(
    t_s: np.ndarray,
    angles_deg: np.ndarray,
    targets_deg: tuple[float, float],
    tol_deg: float,
    hold_s: float,
    run_start_s: float,
) -> float | None:
    """SPEC §3.3 settle: first instant both magnets have been within ``tol_deg`` for ``hold_s``, from the
    run start (None if never). ``angles_deg`` (N, 2) sampled at ``t_s``."""
    return _settle_from_inside(t_s, in_band(angles_deg, targets_deg, tol_deg), hold_s, run_start_s)


def in_band(angles_deg: np.ndarray, targets_deg: tuple[float, float], tol_deg: float) -> np.ndarray:
    """(N,) both magnets within ``tol_deg`` of their targets (angles wrapped or not), in place on one
    temporary (an hour of replay is 18 million rows)."""
    d = angles_deg - np.asarray(targets_deg)[None, :]
    d += 180.0
    np.mod(d, 360.0, out=d)
    d -= 180.0
    np.abs(d, out=d)
    return np.all(d <= tol_deg, axis=1)


def _settle_from_inside(
    t_s: np.ndarray, inside: np.ndarray, hold_s: float, run_start_s: float
) -> float | None:
    """settle_time_s on a precomputed in-band mask."""
    inside = inside & (t_s >= run_start_s)
    if not inside.any():
        return None
    # start of each inside stretch, and whether it lasts hold_s
    starts = np.nonzero(inside & ~np.concatenate([[False], inside[:-1]]))[0]
    ends = np.nonzero(inside & ~np.concatenate([inside[1:], [False]]))[0]
    # the device decides at its loop ticks: a stretch that ends with the record (the run stops the moment
    # it is settled) counts when it is within one loop period of the hold time
    long_enough = np.nonzero(t_s[ends] - t_s[starts] >= hold_s - DEVICE_LOOP_S - 1e-9)[0]
    if len(long_enough) == 0:
        return None
    return float(t_s[starts[long_enough[0]]] + hold_s - run_start_s)


def last_entry_s(t_s: np.ndarray, angles_deg: np.ndarray, targets_deg: tuple[float, float],
                 tol_deg: float) -> float | None:
    """When both magnets last entered the ``tol_deg`` band around their targets and stayed in it to the end
    of the samples (None if they are not in it at the end)."""
    if len(t_s) == 0:
        return None
    return _last_entry_from_inside(t_s, in_band(angles_deg, targets_deg, tol_deg))


def _last_entry_from_inside(t_s: np.ndarray, inside: np.ndarray) -> float | None:
    """last_entry_s on a precomputed in-band mask."""
    if len(t_s) == 0 or not inside[-1]:
        return None
    out = np.nonzero(~inside)[0]
    return float(t_s[out[-1] + 1] if len(out) else t_s[0])


SETTLE_WINDOW_S = 1.0
"""The physics simulation's settle rule (sim_backend.physics.dynamics.SETTLE_WINDOW_S): a last exit from
the band counts only if the record continues this long after it."""
DEVICE_RULE = ("SPEC §3.3, the device's: the first instant both magnets have been within SETTLE_TOL_DEG "
               "of their targets for SETTLE_TIME_S without a break, counted from the run start")
GATE_VIEW_RULE = ("the device's rule on what the gates show of the replay: the device sees the magnets only "
                  "at gate edges, so once the replayed magnets enter the band after an edge they count as in "
                  "it until the next edge (a swing that leaves the band between edges is invisible to the "
                  "device, whose estimate then follows its motion model to the target)")
ENTRY_RULE = ("the last entry of both magnets into the SETTLE_TOL_DEG band within the run window [run "
              "start, run end] (they stay in it to the window's end); the physics simulation's settle rule "
              f"(last exit) when in band for >= {SETTLE_WINDOW_S} s after it (qualifies_physics_rule)")


def settle_metrics(run: RunLog, trace: SimTrace, reported_s: float | None) -> dict[str, Any]:
    """Settle times by three rules, each for measured and simulated on the same window (module docstring).

    * ``device_rule``: measured = what the device reported (it judges its 1 kHz gate estimates); simulated =
      the same rule on the replay's true angles from the run start to the replay end. A replay that
      entered the band later than the device, and that the next run (or the session's ESTOP) moved before
      SETTLE_TIME_S had passed, is ``cut`` (censored by what followed), not "not settled".
    * ``entry_rule``: both sides' last entry into the band within the run window; measured = the device's
      report minus SETTLE_TIME_S (by its rule the band held from then to the run's end), or, for a run the
      device did not settle, the logged MAGNET_STATE estimates (at their rate); with the time in band after
      it, and whether that meets the physics simulation's rule (>= SETTLE_WINDOW_S in band after the last
      exit), which runs of a plan, ended by the device the moment they settle, never do.
    * ``gate_view_rule``: the device's rule on what its gates can show of the replay (GATE_VIEW_RULE):
      the device reports settling on estimates that cannot see a swing between gates, so this, not the true
      angles' rule, is what a replay of a good model reproduces of the device's report."""
    targets = run.targets_deg
    tol = float(run.params.get("SETTLE_TOL_DEG", 0.573))
    hold = float(run.params.get("SETTLE_TIME_S", 0.3))
    window_s = run.run_end_s - run.run_start_s
    out: dict[str, Any] = {
        "measured_s": reported_s, "simulated_s": None, "tolerance_deg": tol, "hold_s": hold,
        "window_s": window_s,
    }
    dev: dict[str, Any] = {"rule": DEVICE_RULE, "measured_s": reported_s,
                           "measured_source": "the device's SCENARIO result (its gate estimates)",
                           "simulated_s": None, "simulated_status": "no targets"}
    ent: dict[str, Any] = {"rule": ENTRY_RULE, "measured_s": None, "measured_source": None,
                           "simulated_s": None}
    out["device_rule"], out["entry_rule"] = dev, ent
    if targets is None:
        return out
    inside = in_band(trace.angle_deg, targets, tol)  # once: every rule reads it
    gate_view: dict[str, Any] = {"rule": GATE_VIEW_RULE, "measured_s": reported_s}
    out["gate_view_rule"] = gate_view
    seen = _seen_in_band(trace.t_s, inside, trace.edge_t_s)
    gate_view["simulated_s"] = _settle_from_inside(trace.t_s, seen, hold, run.run_start_s)
    if gate_view["simulated_s"] is None:
        # in the band (as seen) from an entry to the run's end, which came before SETTLE_TIME_S had passed
        # (the next run of a plan starts the moment the device settles): the settle time the band would give
        # if it held on, marked as cut by the run's end
        lo_i = int(np.searchsorted(trace.t_s, run.run_start_s, side="left"))
        hi_i = int(np.searchsorted(trace.t_s, run.run_end_s, side="right"))
        entry = _last_entry_from_inside(trace.t_s[lo_i:hi_i], seen[lo_i:hi_i])
        if entry is not None:
            gate_view["simulated_s"] = entry + hold - run.run_start_s
            gate_view["cut_by_run_end"] = True
    if reported_s and gate_view["simulated_s"] is not None:
        gate_view["difference_s"] = gate_view["simulated_s"] - float(reported_s)
        gate_view["relative_difference"] = gate_view["difference_s"] / float(reported_s)
    sim = _settle_from_inside(trace.t_s, inside, hold, run.run_start_s)
    lo = int(np.searchsorted(trace.t_s, run.run_start_s, side="left"))
    hi = int(np.searchsorted(trace.t_s, run.run_end_s, side="right"))
    sim_entry = _last_entry_from_inside(trace.t_s[lo:hi], inside[lo:hi])
    if sim is not None:
        dev["simulated_status"] = "settled"
    elif sim_entry is not None:
        dev["simulated_status"] = (
            f"cut: the replay is in the band from {sim_entry - run.run_start_s:.3f} s to the run's end at "
            f"{window_s:.3f} s; what followed the run moved the magnets before SETTLE_TIME_S had passed")
    else:
        dev["simulated_status"] = "not settled"
    dev["simulated_s"] = sim
    if reported_s is not None and sim is not None:
        dev["difference_s"] = sim - float(reported_s)
    if reported_s is not None:
        ent["measured_s"] = float(reported_s) - hold
        ent["measured_source"] = "the device's settle report minus SETTLE_TIME_S"
    elif len(run.magnet_t_s):
        keep = (run.magnet_t_s >= run.run_start_s) & (run.magnet_t_s <= run.run_end_s)
        e = last_entry_s(run.magnet_t_s[keep], run.magnet_deg[keep] % 360.0, targets, tol)
        ent["measured_s"] = None if e is None else e - run.run_start_s
        ent["measured_source"] = "the logged MAGNET_STATE estimates"
    ent["simulated_s"] = None if sim_entry is None else sim_entry - run.run_start_s
    for side in ("measured", "simulated"):
        v = ent[f"{side}_s"]
        ent[f"{side}_in_band_after_s"] = None if v is None else window_s - v
        ent[f"{side}_qualifies_physics_rule"] = v is not None and window_s - v >= SETTLE_WINDOW_S
    if ent["measured_s"] is not None and ent["simulated_s"] is not None:
        ent["difference_s"] = ent["simulated_s"] - ent["measured_s"]
    # the flat keys of earlier metrics.json files (device rule; entry rule)
    out["simulated_s"] = sim
    if "difference_s" in dev:
        out["difference_s"] = dev["difference_s"]
    out["simulated_entry_s"] = ent["simulated_s"]
    out["measured_entry_s"] = ent["measured_s"]
    return out


def _seen_in_band(t_s: np.ndarray, inside: np.ndarray, edge_t_s: np.ndarray) -> np.ndarray:
    """GATE_VIEW_RULE's in-band mask: between two gate edges, in the band from the first sample in it on."""
    if len(t_s) == 0:
        return inside
    seg = np.searchsorted(np.sort(edge_t_s), t_s, side="right")  # samples between the same two edges
    hit = np.where(inside, np.arange(len(t_s)), len(t_s))
    # first in-band sample of each stretch between edges, carried forward within the stretch
    starts = np.r_[0, np.nonzero(np.diff(seg))[0] + 1]
    first = np.minimum.reduceat(hit, starts)
    first_of = np.repeat(first, np.diff(np.r_[starts, len(t_s)]))
    return np.arange(len(t_s)) >= first_of


def _wrap(a: np.ndarray | float) -> np.ndarray | float:
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


@dataclass
class RunComparison:
    """Everything compared for one run (see the module docstring); ``as_dict`` is its metrics.json entry."""

    run: RunLog
    trace: SimTrace
    match: EdgeMatch
    gate_stats: dict[str, Any]
    per_gate: list[dict[str, Any]]
    final: dict[str, Any]
    settle: dict[str, Any]
    cog: dict[str, Any]
    tilt: dict[str, Any]
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {
            "run": self.run.summary(),
            "gates": {
                **self.gate_stats,
                "measured": int(len(self.run.gate_t_s)),
                "predicted": int(
                    np.sum(
                        (self.trace.edge_t_s >= self.run.run_start_s - 1e-9)
                        & (self.trace.edge_t_s <= self.run.run_end_s + 1e-9)
                    )
                ),
                "matched": int(len(self.match.measured)),
                "missing": int(len(self.match.missing)),
                "extra": int(len(self.match.extra)),
                "per_gate": self.per_gate,
            },
            "final_angles": self.final,
            "settle": self.settle,
            "cog": self.cog,
            "tilt": self.tilt,
            "notes": self.notes + self.run.notes,
        }


def run_window_edges(run: RunLog, trace: SimTrace) -> np.ndarray:
    """Indices of the predicted edges inside the run's window (the run's measured edges are in it)."""
    return np.nonzero((trace.edge_t_s >= run.run_start_s - 1e-9) & (trace.edge_t_s <= run.run_end_s + 1e-9))[
        0
    ]


def compare_run(run: RunLog, trace: SimTrace, window_s: float = DEFAULT_MATCH_WINDOW_S) -> RunComparison:
    """Metrics of ``run`` against its replay ``trace`` (the module docstring lists them)."""
    sel = run_window_edges(run, trace)
    m = match_edges(
        run.gate_t_s,
        run.gate_index,
        run.gate_blocked,
        trace.edge_t_s[sel],
        trace.edge_gate[sel],
        trace.edge_blocked[sel],
        window_s,
    )
    m = EdgeMatch(m.measured, sel[m.predicted], m.missing, sel[m.extra])
    err = m.errors_s(run, trace)
    gate_stats = {"time_error": _stats_ms(err), "match_window_ms": window_s * 1e3}
    per_gate = []
    for g in range(32):
        meas_n = int(np.sum(run.gate_index == g))
        pred_n = int(np.sum(trace.edge_gate[sel] == g))
        if meas_n == 0 and pred_n == 0:
            continue
        eg = err[run.gate_index[m.measured] == g]
        per_gate.append({"gate": g, "measured": meas_n, "predicted": pred_n, **_stats_ms(eg)})
    # final angles: the device's last estimate vs the replay's true angles at the same instant
    t_end = run.run_end_s
    sim_final = trace.angles_at(np.array([t_end]))[0]
    stop = run.stop or {}
    dev_final = stop.get("final_angles_deg")
    if dev_final is None and len(run.magnet_deg):
        dev_final = run.magnet_deg[-1].tolist()
    final: dict[str, Any] = {
        "simulated_deg": [float(x) for x in sim_final],
        "measured_deg": [float(x) for x in dev_final] if dev_final else None,
    }
    if dev_final:
        final["difference_deg"] = [float(_wrap(s - d)) for s, d in zip(sim_final, dev_final, strict=True)]
    settle = settle_metrics(run, trace, stop.get("settle_time_s"))
    # CoG trajectory: the device's gate-based estimates vs the replay (eqs. 1-2, M of Table 1)
    cog: dict[str, Any] = {"samples": int(len(run.magnet_t_s))}
    if len(run.magnet_t_s):
        total = 2 * trace.magnet_mass_kg + 2.5
        est = cog_xy(run.magnet_deg, trace.magnet_mass_kg, trace.radius_m, total)
        sim = trace.cog_at(run.magnet_t_s, total)
        d = np.linalg.norm(est - sim, axis=1) * 1e3
        cog.update(
            rms_mm=float(np.sqrt(np.mean(d * d))),
            max_mm=float(d.max()),
            final_measured_m=[float(x) for x in est[-1]],
            final_simulated_m=[float(x) for x in sim[-1]],
        )
    # tilt: measured vs predicted, the constant offset (IMU bias minus tare) estimated
    tilt: dict[str, Any] = {"samples": int(len(run.tilt_t_s))}
    if len(run.tilt_t_s):
        pred = trace.tilt_at(run.tilt_t_s)
        bias = np.mean(run.tilt_deg - pred, axis=0)
        res = run.tilt_deg - pred - bias
        tilt.update(
            bias_deg=[float(x) for x in bias],
            rms_deg=[float(x) for x in np.sqrt(np.mean(res**2, axis=0))],
            max_abs_deg=[float(x) for x in np.abs(res).max(axis=0)],
            measured_range_deg=[float(x) for x in np.ptp(run.tilt_deg, axis=0)],
        )
    notes = []
    if len(m.missing) or len(m.extra):
        notes.append(
            f"{len(m.missing)} measured gate edge(s) not predicted, {len(m.extra)} predicted edge(s) "
            "not measured"
        )
    notes.extend(run.driver.notes)
    input_note = ("the logged COIL_STATEs may not be the coils' input (stamped late, or states never "
                  "reported: see emass.analysis.resim)" if run.coil_record_loss is None else
                  "the coil record's losses (above)" if run.coil_record_loss.changes else "")
    why = f"{input_note}, or the model config is far off" if input_note else "the model config is far off"
    if len(run.gate_t_s) >= 10 and len(m.measured) < 0.9 * len(run.gate_t_s):
        notes.append(f"the replay follows only {len(m.measured)} of {len(run.gate_t_s)} measured gate edges: "
                     f"{why}")
    elif len(run.gate_t_s) >= 10 and trace.recoveries > 0.1 * len(run.gate_t_s):
        notes.append(f"the replay drifted off between gate edges and was re-anchored by more than "
                     f"{ANCHOR_TOL_DEG:g} deg {trace.recoveries} times for {len(run.gate_t_s)} edges (it "
                     f"follows the run only by re-anchoring): {why}")
    if not math.isfinite(run.duration_s) or run.duration_s <= 0:
        notes.append("the run has no duration on the device clock")
    return RunComparison(run, trace, m, gate_stats, per_gate, final, settle, cog, tilt, notes)
