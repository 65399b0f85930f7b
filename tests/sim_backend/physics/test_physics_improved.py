"""Our improved law: Table 2 targets twice as fast as eq. 13, no overshoot beyond one coil, robust."""

from __future__ import annotations

import pytest
from emass.sim_backend.physics.config import SCENARIOS, load_config
from emass.sim_backend.physics.dynamics import LawSpec, Model

CFG = load_config()  # machine coupling, H-bridge: every coil acts on both magnets
PITCH_M = CFG.geometry.circumference_m / CFG.geometry.n_coils
PAPER_CLAIM_S = 1.6


@pytest.mark.parametrize("number", [1, 2, 3, 4])
def test_twice_as_fast_as_eq13(number: int) -> None:
    sc = SCENARIOS[number]
    model = Model(CFG)
    eq13 = model.simulate(LawSpec("eq13", sc.coils, sc.targets_deg), 4.0)
    ours = model.simulate(LawSpec("improved", sc.coils, sc.targets_deg), 3.0)
    assert ours.settle_s() is not None
    # eq. 13 either settles (I, III) or never does on this model (II, IV: see report.md); compare with the
    # paper's own 1.6 s then
    reference = eq13.settle_s() if eq13.settle_s() is not None else PAPER_CLAIM_S
    assert ours.settle_s() <= 0.5 * reference
    assert max(ours.max_overshoot_m) < PITCH_M
    for j in range(2):
        assert abs((ours.final_deg[j] - sc.targets_deg[j] + 180) % 360 - 180) < 0.5


@pytest.mark.parametrize("coupling,driver", [("machine", "bidirectional"), ("paper", "bidirectional"),
                                             ("machine", "unidirectional")])
def test_robust_to_30_percent_force_and_friction_error(coupling: str, driver: str) -> None:
    cfg = CFG.replace(**{"drive.coupling": coupling, "drive.driver": driver})
    model = Model(cfg)
    mu0 = cfg.mechanics.friction_coefficient
    variants = [{"force_scale": fs, "mu": mu * mu0} for fs in (0.7, 0.85, 1.0, 1.15, 1.3)
                for mu in (0.7, 1.0, 1.3)]
    for number, sc in SCENARIOS.items():
        eq13 = model.simulate(LawSpec("eq13", sc.coils, sc.targets_deg), 4.0).settle_s()
        reference = eq13 if eq13 is not None else PAPER_CLAIM_S
        for var, res in zip(variants, model.simulate_batch(LawSpec("improved", sc.coils, sc.targets_deg), 3.0,
                                                           variants), strict=True):
            assert res.settle_s() is not None, (number, var)
            assert res.settle_s() <= 0.5 * reference, (number, var, res.settle_s())
            assert max(res.max_overshoot_m) < PITCH_M, (number, var)


def test_works_on_the_prototypes_unidirectional_switches() -> None:
    """With one-way switches a coil repels magnet 2 (polarity -1): the law pushes it instead of pulling
    (coils behind it; held by the target's two neighbours), so all four scenarios settle as fast."""
    model = Model(CFG.replace(**{"drive.driver": "unidirectional"}))
    for sc in SCENARIOS.values():
        res = model.simulate(LawSpec("improved", sc.coils, sc.targets_deg), 3.0)
        assert res.settle_s() is not None and res.settle_s() < 0.45
        assert max(res.max_overshoot_m) < 0.005
