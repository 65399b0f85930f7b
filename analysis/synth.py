"""Synthetic bench logs of any length, for benchmarks and long-run tests of the analysis.

A real session with the simulated driver runs at a few times real time, so an hour-long log would take
many minutes to record. :func:`write_synthetic_log` writes one directly in the bench's log format
(``bench/docs/LOG_FORMAT.md``, through :class:`emass.bench.log.LogWriter` and the protocol's own
encoders): one run of the Section 6 stepping kind, where each magnet is pulled coil by coil
(``step_s`` per coil, 10 A) a few coils away from its park position and back, again and again. The
measured side is made with the same open-loop physics the analysis uses (:class:`.resim.Resimulator`),
plus what the sensors add: gate latency and uniform jitter, IMU bias and Gaussian noise, centidegree and
microsecond rounding. So the log is consistent with the model, and what it exercises is the analysis's
*speed* and its bookkeeping over long logs; fidelity against the independent plant is tested on logs
recorded from the simulated driver (tests/analysis/test_resim.py).
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from emass.bench.log import LogWriter, RecordKind
from emass.protocol.frames import encode_message
from emass.protocol.messages import (
    PARAM_SPECS,
    CoilState,
    ControlLaw,
    GateEvent,
    MagnetState,
    Param,
    Scenario,
    ScenarioResult,
    ScenarioState,
    ScenarioStatus,
    TiltSample,
)
from emass.sim_backend.physics.config import MechanismConfig, load_config

from .resim import ModelParams, Resimulator

TILT_RATE_HZ = 100.0
MAGNET_RATE_HZ = 20.0
CYCLE_COILS = 4
"""Coils each magnet is stepped away from its park position before it is stepped back."""


@dataclass(frozen=True, slots=True)
class SynthInfo:
    """What was written."""

    path: Path
    run_id: str
    duration_s: float
    gate_events: int
    tilt_samples: int
    coil_states: int
    records: int


def stepping_schedule(duration_s: float, step_s: float, start_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Coil current schedule: magnet 1 (park 90 deg, coil 8) stepped 8 -> 12 -> 8, magnet 2 (coil 24) 24 -> 20
    -> 24, one coil per ``step_s``; magnet 2's coils carry -10 A (polarity -1 is attracted by a negative
    current). Returns (times, (K, 32) currents)."""
    n = int(duration_s / step_s)
    offsets = np.concatenate([np.arange(1, CYCLE_COILS + 1), np.arange(CYCLE_COILS - 1, -1, -1)])
    times = start_s + step_s * np.arange(n + 1)
    cur = np.zeros((n + 1, 32))
    for k in range(n):
        off = offsets[k % len(offsets)]
        cur[k, 8 + off] = 10.0
        cur[k, (24 - off) % 32] = -10.0
    return times, cur  # the last row (all off) ends the run


def write_synthetic_log(path: str | Path, duration_s: float, *, config: MechanismConfig | None = None,
                        params: ModelParams | None = None, step_s: float = 1.0, seed: int = 0) -> SynthInfo:
    """Write a log with one stepping run of ``duration_s`` (module docstring); returns what it holds."""
    cfg = config or load_config()
    rs = Resimulator(cfg)
    p = params or rs.base
    rng = np.random.default_rng(seed)
    t0, run_start = 0.010, 0.050
    coil_t, coil_a = stepping_schedule(duration_s, step_s, run_start)
    run_end = float(coil_t[-1])
    initial = tuple(float(x) for x in cfg.mechanics.initial_deg)
    t, s, _ = rs.integrate(coil_t, coil_a, t0, run_end + 0.2, initial, p)  # type: ignore[arg-type]
    ang = np.degrees(s / cfg.geometry.radius_m)
    te, gate, blocked, mag = rs.gate_edges(t, ang)
    sens = cfg.sensors
    te = te + p.gate_latency_s + rng.uniform(-sens.gate_jitter_s, sens.gate_jitter_s, len(te))
    keep = rs.debounce(te, gate, blocked, mag, PARAM_SPECS[Param.GATE_DEBOUNCE_US].default * 1e-6)
    order = np.argsort(te[keep], kind="stable")
    te, gate, blocked = te[keep][order], gate[keep][order], blocked[keep][order]
    tg, tilt_true = rs.tilt(t, ang, t0, run_end + 0.2, p)
    tilt_t = np.arange(t0, run_end, 1.0 / TILT_RATE_HZ)
    tilt = np.stack([np.interp(tilt_t, tg, tilt_true[:, j]) for j in range(2)], axis=-1)
    tilt = tilt + np.asarray(sens.imu_bias_deg) + rng.normal(0.0, sens.imu_noise_deg, tilt.shape)
    mag_t = np.arange(t0, run_end, 1.0 / MAGNET_RATE_HZ)
    mag_deg = np.stack([np.interp(mag_t, t, ang[:, j]) for j in range(2)], axis=-1) % 360.0

    run_id = str(uuid.uuid4())
    params_now = {spec.name: float(spec.default) for spec in PARAM_SPECS.values()}
    params_now["CONTROL_LAW"] = float(ControlLaw.STEPPING)
    # stream frames on the device clock: (time, kind order, message)
    frames: list[tuple[float, int, object]] = []
    frames += [(float(x), 0, GateEvent(counter=i & 0xFFFF, device_time_us=_us(x), gate=int(g),
                                       blocked=int(b)))
               for i, (x, g, b) in enumerate(zip(te, gate, blocked, strict=True))]
    frames += [(float(x), 1, TiltSample(counter=i & 0xFFFF, device_time_us=_us(x),
                                        roll_cdeg=_i16(r * 100), pitch_cdeg=_i16(q * 100)))
               for i, (x, (r, q)) in enumerate(zip(tilt_t, tilt, strict=True))]
    frames += [(float(x), 2, CoilState.from_currents(i & 0xFFFF, _us(x), [int(round(c * 1000)) for c in row]))
               for i, (x, row) in enumerate(zip(coil_t, coil_a, strict=True))]
    frames += [(float(x), 3, MagnetState(counter=i & 0xFFFF, device_time_us=_us(x),
                                         angle1_cdeg=int(round(a * 100)) % 36000, velocity1_ddeg_s=0,
                                         angle2_cdeg=int(round(b * 100)) % 36000, velocity2_ddeg_s=0,
                                         flags=3))
               for i, (x, (a, b)) in enumerate(zip(mag_t, mag_deg, strict=True))]
    frames += [(run_start, 4, ScenarioStatus(device_time_us=_us(run_start), scenario=int(Scenario.CUSTOM),
                                             law=int(ControlLaw.STEPPING), state=int(ScenarioState.RUNNING),
                                             result=int(ScenarioResult.NONE), progress_pct=0, elapsed_us=0,
                                             angle1_cdeg=9000, angle2_cdeg=27000))]
    frames.sort(key=lambda f: (f[0], f[1]))
    out = Path(path)
    if out.exists():
        out.unlink()
    wall0 = 1_800_000_000_000_000_000
    n_records = 0
    with LogWriter(out, track_latency=False) as log:
        def ev(name: str, at_s: float, **fields: object) -> None:
            log.event(name, int(at_s * 1e9), None, **fields)

        ev("session_start", 0.0, session_id=run_id, port="synthetic://", log_format=1, config={})
        ev("handshake", 0.001, device={"board": "SIMULATED", "firmware": "synthetic"}, params=params_now,
           initial=True)
        ev("run_start", t0, run_id=run_id, kind="custom", backend="SYNTHETIC", port="synthetic://",
           params=params_now, scenario={"scenario": "CUSTOM", "law": "STEPPING", "targets_deg": [90.0, 270.0],
                                        "coils1": [], "coils2": []})
        batch: list[tuple[int, int, int, int | None, bytes, int]] = []
        for seq, (x, _, msg) in enumerate(frames):
            batch.append((RecordKind.RX_FRAME, int(x * 1e9), wall0 + int(x * 1e9), _us(x),
                          encode_message(msg, seq & 0xFFFF), 0))  # type: ignore[arg-type]
            if len(batch) >= 4096:
                log.write_batch(batch)
                n_records += len(batch)
                batch = []
        log.write_batch(batch)
        n_records += len(batch)
        ev("run_stop", run_end, run_id=run_id, status="success", reason="synthetic run complete",
           result="OK", settle_time_s=None, final_angles_deg=[float(x) for x in mag_deg[-1]])
        ev("session_stop", run_end + 0.001)
    return SynthInfo(out, run_id, run_end - run_start, int(len(te)), int(len(tilt_t)), int(len(coil_t)),
                     n_records + 5)


def _us(t_s: float) -> int:
    return int(round(t_s * 1e6))


def _i16(v: float) -> int:
    return max(-32768, min(32767, int(round(v))))
