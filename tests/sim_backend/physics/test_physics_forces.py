"""Force model: filament formulas, the coil profile f(z), repulsion, cross-check against magpylib."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from emass.sim_backend.physics.config import Geometry
from emass.sim_backend.physics.forces import (
    coil_force_per_amp,
    coil_resistance_ohm,
    coil_self_inductance_h,
    force_tables,
    loop_axial_force,
    loop_mutual_inductance,
)

G = Geometry()


def test_axial_force_is_derivative_of_mutual_inductance() -> None:
    h = np.array([-0.02, -0.004, 0.001, 0.003, 0.01, 0.05])
    e = 1e-7
    numeric = (loop_mutual_inductance(0.0104, 0.0075, h + e)
               - loop_mutual_inductance(0.0104, 0.0075, h - e)) / 2 / e
    np.testing.assert_allclose(loop_axial_force(0.0104, 0.0075, h), numeric, rtol=1e-5)


def test_mutual_inductance_far_field_is_dipole() -> None:
    a, b, h = 0.01, 0.008, 0.5
    dipole = 4e-7 * np.pi * np.pi * a**2 * b**2 / (2 * h**3)
    assert float(loop_mutual_inductance(a, b, h)) == pytest.approx(dipole, rel=1e-3)


def test_profile_shape() -> None:
    t = force_tables(G)
    z = np.linspace(0.0005, 0.1, 200)
    f = t.f(z)
    assert np.all(f < 0), "a positive current pulls a +1 magnet back towards the coil centre"
    np.testing.assert_allclose(t.f(-z), -f, atol=1e-12)
    assert 0.015 < t.peak_offset_m < 0.025
    assert 0.1 < t.peak_n_per_a < 0.4
    assert t.f(t.support_m + 0.001) == 0.0
    # the table reproduces the direct computation
    zz = np.array([0.003, 0.0137, 0.0393, 0.07])
    np.testing.assert_allclose(t.f(zz), coil_force_per_amp(G, zz), rtol=2e-3)


def test_repulsion_positive_and_decreasing() -> None:
    t = force_tables(G)
    d = np.linspace(G.magnet_length_m, 0.6, 300)
    fr = t.repulsion(d)
    assert np.all(fr > 0) and np.all(np.diff(fr) < 0)
    # far apart: two dipoles m = B_r V / mu0 on axis, F = 3 mu0 m^2 / (2 pi d^4)
    m = G.magnet_remanence_t / (4e-7 * np.pi) * np.pi * (G.magnet_diameter_m / 2) ** 2 * G.magnet_length_m
    dd = 0.3
    assert float(t.repulsion(dd)) == pytest.approx(3 * 4e-7 * np.pi * m * m / (2 * np.pi * dd**4), rel=0.03)


def test_coil_force_agrees_with_magpylib_lorentz_force() -> None:
    """Independent check: magpylib's field of the coil's loops, Lorentz force on the magnet's sheet."""
    magpy = pytest.importorskip("magpylib")
    winding = G.coil_turns * G.wire_diameter_m
    coil = magpy.Collection()
    for zc in (np.arange(G.coil_turns) + 0.5) / G.coil_turns * winding - winding / 2:
        coil.add(magpy.current.Circle(current=1.0, diameter=2 * G.coil_winding_radius_m, position=(0, 0, zc)))
    n_fil = 60
    k_sheet = G.magnet_remanence_t / (4e-7 * np.pi)
    rm = G.magnet_diameter_m / 2
    for z0 in (0.005, 0.02, 0.0393):
        zf = z0 + (np.arange(n_fil) + 0.5) / n_fil * G.magnet_length_m - G.magnet_length_m / 2
        # B_r at the magnet's radius; for a loop current I (azimuthal), F_z = -I 2 pi r B_r
        b = coil.getB(np.stack([np.full(n_fil, rm), np.zeros(n_fil), zf], axis=-1))
        force = float(np.sum(-(k_sheet * G.magnet_length_m / n_fil) * 2 * np.pi * rm * b[:, 0]))
        ours = float(coil_force_per_amp(G, np.array([z0]))[0])
        assert ours == pytest.approx(force, abs=2e-4), z0


def test_coil_electrical_constants() -> None:
    r = coil_resistance_ohm(G, 1.72e-8)
    assert r == pytest.approx(1.72e-8 * 46 * 2 * np.pi * 0.010425 / (np.pi * 0.000425**2))
    ind = coil_self_inductance_h(G)
    # long-solenoid estimate times Nagaoka's coefficient (about 0.8 for length/diameter ~ 1.9)
    sol = 4e-7 * np.pi * 46**2 * np.pi * 0.010425**2 / (46 * 0.00085)
    assert 0.7 * sol < ind < 0.95 * sol


def test_fem_style_csv_tables(tmp_path) -> None:
    """f(z) and F_r(d) can come from CSV files (as exported from an FEM tool), named in the config."""
    from emass.protocol.errors import ConfigError
    from emass.sim_backend.physics.config import load_config
    from emass.sim_backend.physics.dynamics import Model

    base = force_tables(G)
    z = np.linspace(0.0, 0.12, 241)                     # half profile: mirrored by the loader
    rows = "".join(f"{a},{0.5 * float(base.f(a))}\n" for a in z)
    (tmp_path / "coil.csv").write_text("z_m,f_n_per_a\n" + rows)
    d = np.linspace(0.03, 0.66, 500)
    rows = "".join(f"{a},{2 * float(base.repulsion(a))}\n" for a in d)
    (tmp_path / "rep.csv").write_text("d_m,force_n\n" + rows)
    (tmp_path / "mech.toml").write_text('version = 1\n[forces]\ncoil_profile_csv = "coil.csv"\n'
                                        'repulsion_csv = "rep.csv"\n')
    model = Model(load_config(tmp_path / "mech.toml"))
    probe = np.array([-0.03, -0.01, 0.005, 0.02, 0.05])
    np.testing.assert_allclose(model.tables.f(probe), 0.5 * base.f(probe), rtol=1e-3, atol=1e-6)
    np.testing.assert_allclose(model.tables.repulsion(np.array([0.04, 0.1])), 2 * base.repulsion(np.array(
        [0.04, 0.1])), rtol=5e-3)  # linear resampling of a 1.3 mm CSV grid near contact
    (tmp_path / "bad.toml").write_text('version = 1\n[forces]\ncoil_profile_csv = "nope.csv"\n')
    with pytest.raises(ConfigError, match=r"forces\.coil_profile_csv"):
        load_config(tmp_path / "bad.toml")
    (tmp_path / "cols.csv").write_text("z,f\n0,0\n1,1\n2,2\n3,3\n")
    (tmp_path / "cols.toml").write_text('version = 1\n[forces]\ncoil_profile_csv = "cols.csv"\n')
    with pytest.raises(ConfigError, match="z_m, f_n_per_a"):
        Model(load_config(tmp_path / "cols.toml"))


def test_tables_from_the_disk_cache_are_the_computed_ones(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The cached .npz gives back the computed arrays bit for bit, and a process that finds it there does
    not import scipy (the simulated device's start)."""
    from emass.sim_backend.physics import forces

    monkeypatch.setenv("EMASS_CACHE_DIR", str(tmp_path))
    key = forces._tables_key(G)
    computed = forces._compute_tables(G)
    path = forces._tables_cache_path(key)
    forces._save_tables(path, computed)
    loaded = forces._load_tables(path)
    assert loaded is not None
    for name in forces._TABLE_FIELDS:
        a, b = getattr(loaded, name), getattr(computed, name)
        assert type(a) is type(b) and np.array_equal(a, b)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype
    probe = (
        "import sys; from emass.sim_backend.physics.forces import force_tables;"
        "from emass.sim_backend.physics.config import Geometry; force_tables(Geometry());"
        "print('scipy' in sys.modules)"
    )
    env = {**os.environ, "EMASS_CACHE_DIR": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_an_unreadable_cache_file_is_computed_again(tmp_path: Path) -> None:
    from emass.sim_backend.physics import forces

    bad = tmp_path / "force_tables_bad.npz"
    bad.write_bytes(b"not a zip")
    assert forces._load_tables(bad) is None
    assert forces._load_tables(tmp_path / "absent.npz") is None


def test_the_cached_self_inductance_is_the_computed_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from emass.sim_backend.physics import forces

    monkeypatch.setenv("EMASS_CACHE_DIR", str(tmp_path))
    computed = forces._compute_self_inductance(G)
    forces._self_inductance.cache_clear()
    assert forces.coil_self_inductance_h(G) == computed  # computed, then written
    forces._self_inductance.cache_clear()
    assert list(tmp_path.glob("coil_inductance_*.npz"))
    assert forces.coil_self_inductance_h(G) == computed  # read back
