"""Config loading and validation: Table 1 defaults, errors that name the key."""

from __future__ import annotations

from pathlib import Path

import pytest
from emass.protocol.errors import ConfigError, EmassError
from emass.sim_backend.physics.config import (
    DEFAULT_CONFIG_PATH,
    SCENARIOS,
    coil_centre_deg,
    gate_deg,
    load_config,
    to_dict,
)


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "mech.toml"
    p.write_text(text)
    return p


def test_default_file_holds_table1() -> None:
    cfg = load_config()
    g = cfg.geometry
    assert (g.radius_m, g.n_coils, g.coil_turns) == (0.2, 32, 46)
    assert g.coil_length_m == pytest.approx(2 * 3.141592653589793 * 0.2 / 32, rel=1e-4)
    assert cfg.masses.magnet_mass_kg == 0.04 and cfg.masses.non_moving_mass_kg == 2.5
    assert cfg.total_mass_kg == pytest.approx(2.58)
    assert cfg.dead_band_deg == pytest.approx(0.1125)
    assert load_config(DEFAULT_CONFIG_PATH) == cfg


def test_unknown_key_is_named(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"mechanics\.frictoin_coefficient"):
        load_config(_write(tmp_path, "version = 1\n[mechanics]\nfrictoin_coefficient = 0.1\n"))


def test_unknown_section_is_named(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="electronics"):
        load_config(_write(tmp_path, "version = 1\n[electronics]\nx = 1\n"))


@pytest.mark.parametrize("section,key,value", [
    ("mechanics", "friction_coefficient", "-0.1"),
    ("drive", "max_current_a", "0"),
    ("geometry", "coil_turns", "0"),
    ("simulation", "dt_s", "1.0"),
    ("drive", "coupling", '"both"'),
    ("geometry", "coil_turns", "46.5"),
    ("mechanics", "initial_deg", "[90.0]"),
])
def test_out_of_range_value_names_the_key(tmp_path: Path, section: str, key: str, value: str) -> None:
    with pytest.raises(ConfigError, match=rf"{section}\.{key}") as info:
        load_config(_write(tmp_path, f"version = 1\n[{section}]\n{key} = {value}\n"))
    assert isinstance(info.value, EmassError) and isinstance(info.value, ValueError)


def test_version_missing_or_wrong(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="version"):
        load_config(_write(tmp_path, "[drive]\nmax_current_a = 5.0\n"))
    with pytest.raises(ConfigError, match="version = 2"):
        load_config(_write(tmp_path, "version = 2\n"))


def test_bad_toml_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(_write(tmp_path, "version = = 1"))
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml")


def test_cross_checks(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="magnet_diameter_m"):
        load_config(_write(tmp_path, "version = 1\n[geometry]\nmagnet_diameter_m = 0.018\n"))
    with pytest.raises(ConfigError, match="initial_deg"):
        load_config(_write(tmp_path, "version = 1\n[mechanics]\ninitial_deg = [90.0, 92.0]\n"))


def test_partial_file_and_replace_roundtrip(tmp_path: Path) -> None:
    cfg = load_config(_write(tmp_path, "version = 1\n[drive]\nmax_current_a = 5.0\n"))
    assert cfg.drive.max_current_a == 5.0 and cfg.geometry.radius_m == 0.2
    cfg2 = cfg.replace(**{"drive.coupling": "paper", "mechanics.initial_deg": [80.0, 260.0]})
    assert cfg2.drive.coupling == "paper" and cfg2.mechanics.initial_deg == (80.0, 260.0)
    assert to_dict(cfg2)["drive"]["coupling"] == "paper"
    with pytest.raises(ConfigError, match=r"drive\.nope"):
        cfg.replace(**{"drive.nope": 1})


def test_geometry_and_scenarios() -> None:
    assert coil_centre_deg(8) == 90.0 and coil_centre_deg(24) == 270.0
    assert gate_deg(0) == pytest.approx(5.625) and gate_deg(31) == pytest.approx(354.375)
    # Section 3.4 coil sets in the paper's numbering; Table 2 targets
    assert SCENARIOS[1].paper_coils == ((10, 11, 12, 13, 14, 15), (24, 23, 22, 21, 20, 19))
    assert SCENARIOS[2].paper_coils[1] == (26, 27) and len(SCENARIOS[2].coils[0]) == 14
    assert SCENARIOS[4].paper_coils == ((8, 7), tuple(range(24, 10, -1)))
    assert [s.targets_deg for s in SCENARIOS.values()] == [(157.5, 202.5), (247.5, 292.5), (22.5, 337.5),
                                                           (67.5, 112.5)]
    for sc in SCENARIOS.values():
        for j in range(2):  # every coil set ends on its target coil
            assert coil_centre_deg(sc.coils[j][-1]) == sc.targets_deg[j]
