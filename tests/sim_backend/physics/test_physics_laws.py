"""Control laws as the driver and firmware see them: eqs. 11-13 exactly, stepping, the improved law."""

from __future__ import annotations

import numpy as np
import pytest
from emass.protocol.errors import ConfigError
from emass.sim_backend.physics.config import SCENARIOS, load_config
from kernel_laws import (
    CoilSequenceLaw,
    ImprovedLaw,
    SingleCoilBrakingLaw,
    SingleCoilDriveLaw,
    SteppingLaw,
    scenario_law,
)

CFG = load_config()
DB = CFG.dead_band_deg  # 0.1125 deg


def on(currents: np.ndarray) -> set[int]:
    return {int(c) for c in np.nonzero(currents)[0]}


def test_eq11_on_until_the_centre() -> None:
    law = SingleCoilDriveLaw(CFG, coil_sets=((1,), ()), targets_deg=(11.25, 0.0))
    assert law.currents(0.0, (0.0, 180.0))[1] == 10.0
    assert law.currents(0.0, (11.2, 180.0))[1] == 10.0
    assert law.currents(0.0, (11.3, 180.0))[1] == 0.0


def test_eq12_dead_band() -> None:
    law = SingleCoilBrakingLaw(CFG, coil_sets=((1,), ()), targets_deg=(11.25, 0.0))
    assert law.currents(0.0, (11.25 - 0.9 * DB, 180.0))[1] == 0.0
    assert law.currents(0.0, (11.25 + 0.9 * DB, 180.0))[1] == 0.0
    assert law.currents(0.0, (11.25 - 1.1 * DB, 180.0))[1] == 10.0
    assert law.currents(0.0, (11.25 + 1.1 * DB, 180.0))[1] == 10.0


def test_eq13_truth_table() -> None:
    law = CoilSequenceLaw(CFG, coil_sets=((1, 2, 3, 4), ()), targets_deg=(22.5, 0.0))
    assert on(law.currents(0.0, (5.0, 180.0))) == {1, 2, 3, 4}       # before all coils, before the target
    assert on(law.currents(0.0, (15.0, 180.0))) == {2, 3, 4}         # coil 2 (index 1) passed: off
    assert on(law.currents(0.0, (22.5 + 0.5 * DB, 180.0))) == set()  # in the dead band: all off
    assert on(law.currents(0.0, (25.0, 180.0))) == {1, 2}            # past the target: coils behind brake
    assert on(law.currents(0.0, (40.0, 180.0))) == {1, 2, 3}         # the third coil passed too


def test_eq13_across_zero_degrees() -> None:
    law = CoilSequenceLaw(CFG, coil_sets=((0,), ()), targets_deg=(0.0, 180.0))
    assert on(law.currents(0.0, (350.0, 180.0))) == {0}   # 350 deg is "before" coil 0 at 0/360 deg
    assert on(law.currents(0.0, (10.0, 180.0))) == {0}    # past it: braking
    assert on(law.currents(0.0, (0.0, 180.0))) == set()


def test_magnet_2_gets_negative_current_with_an_h_bridge_and_positive_with_switches() -> None:
    sc = SCENARIOS[1]
    bi = scenario_law("eq13", sc, CFG).currents(0.0, (90.0, 270.0))
    assert np.all(bi[list(sc.coils[0])] == 10.0) and np.all(bi[list(sc.coils[1])] == -10.0)
    uni_cfg = CFG.replace(**{"drive.driver": "unidirectional"})
    uni = scenario_law("eq13", sc, uni_cfg).currents(0.0, (90.0, 270.0))
    assert np.all(uni[list(sc.coils[1])] == 10.0)


def test_stepping_schedule() -> None:
    sc = SCENARIOS[1]
    law = SteppingLaw(CFG, coil_sets=sc.coils, targets_deg=sc.targets_deg, dwell_s=1.0)
    assert on(law.currents(0.5, (90.0, 270.0))) == {sc.coils[0][0], sc.coils[1][0]}
    assert on(law.currents(2.5, (90.0, 270.0))) == {sc.coils[0][2], sc.coils[1][2]}
    assert on(law.currents(60.0, (90.0, 270.0))) == {sc.coils[0][-1], sc.coils[1][-1]}  # last coil holds


def test_improved_law_drives_brakes_and_holds() -> None:
    law = ImprovedLaw(CFG, coil_sets=SCENARIOS[1].coils, targets_deg=(157.5, 202.5))
    r = CFG.geometry.radius_m
    # at rest at 90 deg, target ahead: the two coils ahead (10, 11 paper = indices 9, 10) pull
    i = law.currents(0.0, (90.0, 270.0), (0.0, 0.0))
    assert i[9] == 10.0 and i[10] == 10.0 and i[8] == 0.0
    assert i[23] == -10.0 and i[22] == -10.0     # magnet 2 (-1) pulled towards lower angles
    # fast, close to the target: above the braking curve -> the coils behind brake
    v = np.degrees(2.0 / r)  # 2 m/s
    i = law.currents(0.0, (150.0, 270.0), (v, 0.0))
    assert i[14] == 0.0 and i[13] == 10.0 and i[12] == 10.0   # coils 14, 13 (paper) behind it
    # arrived slowly: hold on the target coil only, at the holding current
    law.reset()
    i = law.currents(0.0, (157.45, 202.55), (0.0, 0.0))
    assert on(i) == {14, 18} and i[14] == pytest.approx(4.0) and i[18] == pytest.approx(-4.0)


def test_improved_law_pushes_magnet_2_with_one_way_switches() -> None:
    cfg = CFG.replace(**{"drive.driver": "unidirectional"})
    law = ImprovedLaw(cfg, coil_sets=SCENARIOS[1].coils, targets_deg=(157.5, 202.5))
    # magnet 2 at rest at 270 deg must go down: the coils above it (paper 26, 27 = indices 25, 26) push it
    i = law.currents(0.0, (90.0, 270.0), (0.0, 0.0))
    assert i[25] == 10.0 and i[26] == 10.0 and i[23] == 0.0 and i[22] == 0.0
    assert i[9] == 10.0 and i[10] == 10.0            # magnet 1 is still pulled
    assert np.all(i >= 0.0)
    law.reset()
    i = law.currents(0.0, (157.45, 202.55), (0.0, 0.0))
    assert on(i) == {14, 17, 19}                     # magnet 2 held by the two neighbours of coil 19 (paper)


def test_bad_inputs() -> None:
    law = CoilSequenceLaw(CFG, coil_sets=((1,), ()), targets_deg=(11.25, 0.0))
    with pytest.raises(ConfigError, match="one value per magnet"):
        law.currents(0.0, (1.0,))
    with pytest.raises(ConfigError, match="non-finite"):
        law.currents(0.0, (float("nan"), 0.0))
    with pytest.raises(ConfigError, match="coil index 40"):
        CoilSequenceLaw(CFG, coil_sets=((40,), ()), targets_deg=(0.0, 0.0))
    with pytest.raises(ConfigError, match="scenario law"):
        scenario_law("eq11", SCENARIOS[1], CFG)
