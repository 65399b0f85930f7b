"""Why the firmware's estimator carries a motion model (firmware_arduino/docs/DESIGN.md, Magnet estimation).

The improved law (sim_backend/physics/laws.py) closed on gate estimates of emass.sim_backend.estimator,
against the lockstep Plant with the board's one-way switches: with the model-based prediction (what the
firmware now does) malfunction 1 settles; with dead reckoning (what the firmware did) it never settles.
"""

from __future__ import annotations

import numpy as np
import pytest
from emass.sim_backend.estimator import GateEstimator, PhysicsMotionModel
from emass.sim_backend.physics.config import SCENARIOS, load_config
from emass.sim_backend.physics.laws import ImprovedLaw
from emass.sim_backend.physics.plant import Plant


def _closed_loop(with_model: bool, duration_s: float = 1.2) -> tuple[float, float]:
    """(last time a magnet was beyond the settle tolerance, largest error over the last 0.4 s), deg."""
    cfg = load_config().replace(**{"drive.driver": "unidirectional"})
    sc = SCENARIOS[1]
    plant = Plant(cfg, seed=1)
    law = ImprovedLaw(cfg, coil_sets=sc.coils, targets_deg=sc.targets_deg)
    model = PhysicsMotionModel(cfg) if with_model else None
    est = GateEstimator(tuple(cfg.mechanics.initial_deg), model=model)
    tol_deg = np.degrees(cfg.simulation.settle_tolerance_m / cfg.geometry.radius_m)
    last_out, late_err = 0.0, 0.0
    while plant.time_s < duration_s:
        t = plant.time_s
        est.predict(t)
        cur = law.currents(t, est.angles_deg(), est.velocities_deg_s())
        plant.set_coil_currents(cur)
        est.set_coil_currents(list(cur), t)
        for e in plant.advance(0.001):  # the firmware's 1 ms control tick
            est.on_edge(e.gate, e.blocked, e.t_s)
        err = [abs((plant.angles_deg[j] - sc.targets_deg[j] + 180) % 360 - 180) for j in range(2)]
        if max(err) > tol_deg:
            last_out = plant.time_s
        if plant.time_s > duration_s - 0.4:
            late_err = max(late_err, *err)
    return last_out, late_err


@pytest.mark.slow
def test_improved_law_needs_the_model_based_estimator() -> None:
    settle_model, err_model = _closed_loop(True)
    settle_dead, err_dead = _closed_loop(False)
    print(f"model: settled {settle_model:.3f} s, late error {err_model:.2f} deg; "
          f"dead reckoning: out of tolerance until {settle_dead:.3f} s, late error {err_dead:.2f} deg")
    assert settle_model <= 0.8 and err_model < 0.6
    assert err_dead > 2.0, "dead reckoning settled: the motion model would not be the fix"
