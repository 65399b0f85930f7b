"""Test helper: the physics kernel's laws (eqs. 11, 12, 13, Section 6 stepping, improved) one tick at a time.

The device's laws are the firmware's (firmware_arduino/core/fw_laws.cpp); the kernel keeps the same laws on
true positions for the paper's reproduction. Here each is an object with ``currents(t_s, angles_deg,
velocities_deg_s) -> np.ndarray`` so that tests and benchmarks can drive the lockstep Plant with them. The
decision logic runs in the C kernel (``kernel.c``: ``law_eq11`` .. ``law_improved``), the same code
:meth:`Model.simulate` uses.

Per magnet a law asks each coil for an *attraction* of up to i_max; the requests become coil currents by the
machine's coupling: with an H-bridge (``bidirectional``) coil c carries p1 * req1[c] + p2 * req2[c] (magnet
polarities p = +1, -1, ARCHITECTURE.md), so both magnets are attracted as asked; with the prototype's
bipolar switches (``unidirectional``) a coil can only be switched on, req1[c] + req2[c] >= 0, which pulls
magnet 1 and *pushes* magnet 2.

The improved law (:class:`ImprovedLaw`), for porting to the firmware
--------------------------------------------------------------------
Inputs per magnet: estimated arc position s (m) and velocity v (m/s), target s_d; constants: coil pitch P
(39.27 mm), i_max, i_hold (4 A), a_b (assumed braking deceleration, default 9 m/s^2), w (switch
distance, 3 mm), hold thresholds (enter |e| < 1 mm and |v| < 0.05 m/s, exit |e| > 4 mm). Every control tick:

1. e = wrap(s_d - s) (into [-C/2, C/2), C = 32 P), u = sign(e).
2. Hold: if holding and |e| > exit: leave hold; if not holding and |e| < enter and |v| < v_enter: hold.
   While holding, only the target coil is on, at the holding current (4 A: below the 6.2 A a coil can carry
   continuously, and ~0.07 N of restoring force at 1 mm, more than the other magnet's repulsion, 0.026 N at
   45 deg, plus friction, 0.020 N).
3. Otherwise choose the force direction sigma: sigma = u if the magnet moves away from the target (v u < 0)
   or is below the braking curve (v^2 < 2 a_b |e|); else sigma = -u (brake).
4. Energise, at i_max, the two nearest coils whose centres lie in direction sigma at more than w from the
   magnet: with x = s / P, k = floor(x + w / P) + 1 for sigma > 0 (coils k, k+1), k = ceil(x - w / P) - 1
   for sigma < 0 (coils k, k-1), indices mod 32.

Unidirectional switches (the prototype): a switched-on coil repels magnet 2 (polarity -1), so for that
magnet step 4 picks the two nearest coils on the *other* side (direction -sigma, beyond w: a coil behind the
magnet pushes it forward) and step 2 holds it with the target coil's two neighbours (each pushes it back
towards the target). Magnet 1 and every magnet on an H-bridge use the attracting form above.

All comparisons are of distances against constants: in the firmware use integer micrometres for s and e,
mm/s for v, and compare v^2 against 2 a_b |e| in 64-bit integers (no square root, no division); s and v
come from the gate estimator (a gate edge gives s exactly, the time between edges gives v). a_b is set below
the smallest braking deceleration the two-coil commutation gives at force scale 0.7 (about 10 m/s^2 with the
coil profile of forces.py), so a +-30% error in force scale or friction cannot make it overshoot by more
than the few millimetres the holding coil absorbs.
"""

from __future__ import annotations

import ctypes as C
import math
from collections.abc import Sequence

import numpy as np
from emass.protocol.errors import ConfigError
from emass.sim_backend.physics import kernel as K
from emass.sim_backend.physics.config import MechanismConfig, Scenario, load_config
from emass.sim_backend.physics.dynamics import ImprovedParams, LawSpec, Model


class ControlLaw:
    """Base: a law over per-magnet coil sets (0-based coil indices) towards per-magnet targets (deg)."""

    kind: str = ""

    def __init__(self, config: MechanismConfig | None = None, *,
                 coil_sets: Sequence[Sequence[int]] = ((), ()),
                 targets_deg: Sequence[float] = (0.0, 0.0), **params: object) -> None:
        self.config = config or load_config()
        sets = tuple(tuple(int(c) for c in s) for s in coil_sets)
        sets = (sets + ((), ()))[:2]
        targets = (tuple(float(t) for t in targets_deg) + (0.0, 0.0))[:2]
        self.spec = LawSpec(self.kind, sets, targets, **params)  # type: ignore[arg-type]
        self._model = Model(self.config)
        self._run = self._model.run_struct(self.spec, duration_s=self.config.simulation.dt_s,
                                           n_magnets=2)
        self._state = K.State()
        self._out = (C.c_double * K.MAX_COILS)()

    def reset(self) -> None:
        """Forget internal state (the improved law's hold flags)."""
        self._state = K.State()

    def currents(self, t_s: float, angles_deg: Sequence[float],
                 velocities_deg_s: Sequence[float] = (0.0, 0.0)) -> np.ndarray:
        """Signed coil currents (A, one per coil) for the given magnet positions and velocities."""
        if len(angles_deg) != 2 or len(velocities_deg_s) != 2:
            raise ConfigError("currents(): angles_deg and velocities_deg_s need one value per magnet (2)")
        vals = [*angles_deg, *velocities_deg_s, t_s]
        if not all(math.isfinite(float(x)) for x in vals):
            raise ConfigError(f"currents(): non-finite input {vals}")
        st = self._state
        r = self.config.geometry.radius_m
        for j in range(2):
            st.s[j] = math.radians(float(angles_deg[j])) * r
            st.v[j] = math.radians(float(velocities_deg_s[j])) * r
        st.t = float(t_s)
        self._model.lib.em_law_commands(C.byref(self._model.handle.struct), C.byref(self._run),
                                        C.byref(st), self._out)
        return np.array(self._out[: self.config.geometry.n_coils])


class SingleCoilDriveLaw(ControlLaw):
    """Eq. 11: i = i_max while phi_m < phi_c, else 0 (Section 3.3.1)."""

    kind = "eq11"


class SingleCoilBrakingLaw(ControlLaw):
    """Eq. 12: i = i_max while |phi_m - phi_c| > delta (dead band 1% of a coil, Section 3.3.2)."""

    kind = "eq12"


class CoilSequenceLaw(ControlLaw):
    """Eq. 13: a coil is on while the magnet is before it and before the target, or past it and past the
    target (+-delta); Sections 3.3.3 and 3.4."""

    kind = "eq13"


class SteppingLaw(ControlLaw):
    """Section 6 prototype: the coils of the set powered one after the other for ``dwell_s`` each (1 s in
    the paper), the last one left on."""

    kind = "stepping"


class ImprovedLaw(ControlLaw):
    """Our switching-curve law with coil commutation and a holding coil (module docstring, steps 1-4)."""

    kind = "improved"

    def __init__(self, config: MechanismConfig | None = None, *,
                 coil_sets: Sequence[Sequence[int]] = ((), ()),
                 targets_deg: Sequence[float] = (0.0, 0.0), improved: ImprovedParams | None = None) -> None:
        super().__init__(config, coil_sets=coil_sets, targets_deg=targets_deg,
                         improved=improved or ImprovedParams())


LAWS: dict[str, type[ControlLaw]] = {cls.kind: cls for cls in (SingleCoilDriveLaw, SingleCoilBrakingLaw,
                                                                CoilSequenceLaw, SteppingLaw, ImprovedLaw)}


def scenario_law(kind: str, scenario: Scenario, config: MechanismConfig | None = None) -> ControlLaw:
    """The law ``kind`` (eq13, stepping, improved) set up for a Table 2 scenario."""
    if kind not in ("eq13", "stepping", "improved"):
        raise ConfigError(f"scenario law {kind!r} is not one of eq13, stepping, improved")
    return LAWS[kind](config, coil_sets=scenario.coils, targets_deg=scenario.targets_deg)
