"""The improved law closed on gate estimates, as the firmware will run it: no true positions, 1 kHz ticks.

Uses the simulated driver's gate estimator (emass.sim_backend.estimator, the firmware's algorithm) with its
model-based prediction between edges; the plant is the lockstep Plant with gate latency and jitter.
"""

from __future__ import annotations

import numpy as np
import pytest
from emass.sim_backend.estimator import GateEstimator, PhysicsMotionModel
from emass.sim_backend.physics.config import SCENARIOS, MechanismConfig, load_config
from emass.sim_backend.physics.laws import scenario_law
from emass.sim_backend.physics.plant import Plant

CFG = load_config()
PITCH_DEG = 11.25


def closed_loop_on_gates(number: int, plant_cfg: MechanismConfig = CFG, duration_s: float = 1.8,
                         tick_s: float = 0.001) -> tuple[float, float, np.ndarray]:
    """Run; return (last time a magnet was > 2 mm from its target, worst overshoot in deg, final angles)."""
    sc = SCENARIOS[number]
    plant = Plant(plant_cfg, seed=number)
    # the law and the estimator know the driver but only the nominal force scale and friction
    nominal = CFG.replace(**{"drive.driver": plant_cfg.drive.driver})
    law = scenario_law("improved", sc, nominal)
    est = GateEstimator(tuple(CFG.mechanics.initial_deg), model=PhysicsMotionModel(nominal))
    tol_deg = np.degrees(CFG.simulation.settle_tolerance_m / CFG.geometry.radius_m)
    start = CFG.mechanics.initial_deg
    direction = [np.sign((sc.targets_deg[j] - start[j] + 180) % 360 - 180) for j in range(2)]
    last_out, overshoot = 0.0, 0.0
    while plant.time_s < duration_s:
        t = plant.time_s
        est.predict(t)
        cur = law.currents(t, est.angles_deg(), est.velocities_deg_s())
        plant.set_coil_currents(cur)
        est.set_coil_currents(list(cur), t)
        for e in plant.advance(tick_s):
            est.on_edge(e.gate, e.blocked, e.t_s)
        err = [(plant.angles_deg[j] - sc.targets_deg[j] + 180) % 360 - 180 for j in range(2)]
        if max(abs(x) for x in err) > tol_deg:
            last_out = plant.time_s
        overshoot = max(overshoot, *(direction[j] * err[j] for j in range(2)))
    return last_out, overshoot, plant.angles_deg


@pytest.mark.parametrize("driver", ["bidirectional", "unidirectional"])
@pytest.mark.parametrize("number", [1, 2, 3, 4])
def test_improved_law_on_gate_estimates(number: int, driver: str) -> None:
    settle, overshoot, final = closed_loop_on_gates(number, CFG.replace(**{"drive.driver": driver}))
    print(f"malfunction {number}, {driver}: settle {settle:.3f} s on gate estimates, "
          f"overshoot {overshoot:.2f} deg")
    assert settle <= 0.8, "at least twice as fast as eq. 13's 1.6 s"
    assert overshoot < PITCH_DEG
    np.testing.assert_allclose(final, SCENARIOS[number].targets_deg, atol=0.6)


@pytest.mark.parametrize("force_scale,mu", [(0.7, 0.065), (1.3, 0.035)])
def test_improved_law_on_gate_estimates_with_model_error(force_scale: float, mu: float) -> None:
    plant_cfg = CFG.replace(**{"mechanics.force_scale": force_scale, "mechanics.friction_coefficient": mu})
    settle, overshoot, _ = closed_loop_on_gates(2, plant_cfg)
    print(f"force x{force_scale}, mu {mu}: settle {settle:.3f} s, overshoot {overshoot:.2f} deg")
    assert settle <= 0.8 and overshoot < PITCH_DEG
