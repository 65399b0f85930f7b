"""The sweep spec: validation (unknown keys named in one line), points, ids and seeds."""

from __future__ import annotations

from pathlib import Path

import pytest
from emass.protocol.errors import ConfigError
from emass.sweep.spec import load_spec, parse_spec, point_seed, points
from sweep_helpers import small_spec


def test_points_are_deterministic_and_numbered() -> None:
    spec = parse_spec(small_spec())
    assert spec.n_points == 2 * 6 * 20
    a, b = points(spec), points(parse_spec(small_spec()))
    assert [p.point_id for p in a] == list(range(spec.n_points))
    assert a == b
    assert len({p.seed for p in a}) == spec.n_points
    assert a[7].seed == point_seed(0, 7)
    assert points(spec, [5, 100]) == [a[5], a[100]]
    assert {p.scenario for p in a[:120]} == {1} and {p.scenario for p in a[120:]} == {3}
    fs = [p.params["mechanics.force_scale"] for p in a[:20]]
    assert all(0.8 <= x <= 1.2 for x in fs)
    # Latin hypercube: one draw in each of the 20 strata
    assert sorted(int((x - 0.8) / 0.4 * 20) for x in fs) == list(range(20))


def test_seed_changes_draws_and_seeds_digest_ignores_task_size() -> None:
    a = parse_spec(small_spec())
    b = parse_spec(small_spec(seed=3))
    assert points(a)[0].params != points(b)[0].params and points(a)[0].seed != points(b)[0].seed
    assert a.digest() == parse_spec(small_spec(points_per_task=7)).digest()
    assert a.digest() != b.digest()


def test_unknown_keys_named_in_one_line() -> None:
    with pytest.raises(ConfigError) as e:
        parse_spec(small_spec(colour="red", workers=3))
    assert "unknown keys colour, workers" in str(e.value) and "\n" not in str(e.value)
    raw = small_spec()
    raw["grid"] = {"mechanics": {"fricton": [0.1]}, "drive": {"max_curent_a": [5]}}
    with pytest.raises(ConfigError, match=r"unknown keys drive.max_curent_a, mechanics.fricton \(keys are"):
        parse_spec(raw)
    with pytest.raises(ConfigError, match="unknown key law.gain"):
        parse_spec(small_spec(grid={"law": {"gain": [1.0]}}))


@pytest.mark.parametrize(("over", "match"), [
    ({"backend": "gpu"}, "backend = 'gpu' is not one of physics, sim, emu"),
    ({"version": 2}, "version = 2"),
    ({"laws": ["eq14"]}, "unknown key eq14"),
    ({"scenarios": [5]}, "scenarios"),
    ({"seeds": 3}, "physics backend is deterministic"),
    ({"grid": {"mechanics": {"friction_coefficient": [5.0]}}}, "mechanics.friction_coefficient: 5.0 is out"),
    ({"random": {"n": 5, "drive": {"max_current_a": [-1, 5]}}}, "drive.max_current_a: -1"),
    ({"random": {"n": 5, "drive": {"max_current_a": [6, 5]}}}, "min 6 must be < max 5"),
    ({"random": {"n": 0, "drive": {"max_current_a": [4, 5]}}}, "random.n = 0"),
    ({"grid": {"link": {"loss": [0.01]}}}, "link impairments are swept on backend sim only"),
    ({"backend": "sim", "grid": {"geometry": {"n_coils": [16]}}}, "the firmware drives 32 coils"),
    ({"physics": {"electric": True}}, r"\[physics\]: unknown key electric"),
])
def test_bad_specs_name_the_problem(over: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        parse_spec(small_spec(**over))


def test_load_spec_file(tmp_path: Path) -> None:
    p = tmp_path / "s.toml"
    p.write_text('version = 1\nbackend = "sim"\nscenarios = [1]\nseeds = 3\n'
                 '[grid]\nlink.loss = [0.0, 0.01]\n')
    spec = load_spec(p)
    assert spec.n_points == 6 and spec.points_per_task == 1 and spec.laws == ("default",)
    assert [p.params["link.loss"] for p in points(spec)] == [0.0, 0.0, 0.0, 0.01, 0.01, 0.01]
    with pytest.raises(ConfigError, match="not valid TOML"):
        p.write_text("version = ")
        load_spec(p)
