"""Scene files: the built-in scenes load, and every class of bad input gets a clear message."""

import pytest

import warpmag
from warpmag import scenes
from warpmag.scene import SceneError, load_scene, parse_scene

GOOD = """
[simulation]
dt = 1e-5
steps = 10

[particles]
count = 10

[[particles.shapes]]
a = [0.3e-3, 0.5e-3]
b = 0.1e-3
c = 0.05e-3

[[sources]]
type = "cuboid"
center = [0, 0, -0.01]
dimensions = [0.02, 0.01, 0.01]
polarization = [1.0, 0, 0]
"""


def test_builtin_scenes_load_with_the_paper_counts():
    """Load the three paper scenes with their default particle counts."""
    counts = {n: load_scene(n).particles.count for n in scenes.scene_names()}
    assert counts["bar_magnet"] == 6000
    assert counts["two_solenoids"] == 30000
    assert counts["four_wires"] == 100000
    s = load_scene("bar_magnet")
    assert s.plate_z == 0.0 and s.sources[0].type == "cuboid"
    assert [x.type for x in load_scene("four_wires").sources] == ["wire"] * 4


def test_good_scene_parses(tmp_path):
    """Parse a valid scene file and keep its text and path."""
    p = tmp_path / "mine.toml"
    p.write_text(GOOD)
    s = load_scene(p)
    assert s.simulation.dt == 1e-5 and s.particles.shapes[0].a == (0.3e-3, 0.5e-3)
    assert s.text == GOOD and s.path == str(p) and s.name == "mine"


def _err(text, tmp_path, name="bad.toml"):
    p = tmp_path / name
    p.write_text(text)
    with pytest.raises(SceneError) as exc:
        load_scene(p)
    return str(exc.value), str(p)


def test_unknown_key_names_file_key_and_allowed_keys(tmp_path):
    """Reject an unknown key, naming the file, the key and the allowed keys."""
    msg, path = _err(GOOD.replace("steps = 10", "stepz = 10"), tmp_path)
    assert path in msg and "simulation.stepz" in msg and "unknown key" in msg
    assert "dt" in msg and "steps" in msg and "gravity" in msg


def test_wrong_type_is_reported(tmp_path):
    """Reject a value of the wrong type, naming the key and the value given."""
    msg, path = _err(GOOD.replace("count = 10", 'count = "many"'), tmp_path)
    assert path in msg and "particles.count" in msg and "'many'" in msg


def test_negative_length_is_reported(tmp_path):
    """Reject a negative semi-axis and a negative time step."""
    msg, _ = _err(GOOD.replace("b = 0.1e-3", "b = -0.1e-3"), tmp_path)
    assert "particles.shapes[0].b" in msg and "positive length" in msg
    msg, _ = _err(GOOD.replace("dt = 1e-5", "dt = -1e-5"), tmp_path)
    assert "simulation.dt" in msg


def test_reversed_range_is_reported(tmp_path):
    """Reject a [min, max] range with min > max."""
    msg, _ = _err(GOOD.replace("[0.3e-3, 0.5e-3]", "[0.5e-3, 0.3e-3]"), tmp_path)
    assert "particles.shapes[0].a" in msg and "min <= max" in msg


def test_unknown_source_type_lists_allowed_types(tmp_path):
    """Reject an unknown source type and list the known ones."""
    msg, _ = _err(GOOD.replace('type = "cuboid"', 'type = "horseshoe"'), tmp_path)
    assert "sources[0]" in msg and "cuboid" in msg and "solenoid" in msg and "wire" in msg


def test_unknown_source_key_lists_that_sources_keys(tmp_path):
    """Reject a key a source does not have, listing that source type's keys."""
    msg, _ = _err(GOOD.replace("dimensions =", "size ="), tmp_path)
    assert "sources[0].size" in msg and "dimensions" in msg and "polarization" in msg


def test_rotation_must_be_a_unit_quaternion(tmp_path):
    """Reject a source's or a box collider's rotation whose norm is not 1 (a mistyped component),
    naming the key and the norm; accept one rounded to six decimals."""
    pol = GOOD[GOOD.index("polarization"):].splitlines()[0]
    msg, _ = _err(GOOD.replace(pol, pol + "\nrotation = [0.0, 0.0, -0.92388, 0.82683]"), tmp_path)
    assert "sources[0].rotation" in msg and "unit quaternion" in msg and "1.2398" in msg
    p = tmp_path / "ok.toml"
    p.write_text(GOOD.replace(pol, pol + "\nrotation = [0.0, 0.0, -0.923880, 0.382683]"))
    assert load_scene(p).sources[0].rotation == (0.0, 0.0, -0.92388, 0.382683)
    box = '\n[[colliders]]\ntype = "box"\ncenter = [0.0, 0.0, 0.01]\ndimensions = [0.01, 0.01, 0.01]\nrotation = [0.0, 0.0, 0.0, 2.0]\n'
    msg, _ = _err(GOOD + box, tmp_path, name="box.toml")
    assert "colliders[0].rotation" in msg and "norm is 2" in msg


def test_missing_file_and_bad_toml(tmp_path):
    """Report a missing file (listing built-ins) and a file that is not TOML."""
    with pytest.raises(SceneError) as exc:
        load_scene(tmp_path / "nope.toml")
    assert "nope.toml" in str(exc.value) and "no such file" in str(exc.value)
    with pytest.raises(SceneError) as exc:
        load_scene("no_such_scene")
    assert "bar_magnet" in str(exc.value)
    msg, path = _err("[simulation\ndt = 1", tmp_path)
    assert path in msg and "not valid TOML" in msg


def test_strew_region_outside_plate_is_rejected(tmp_path):
    """Reject a strewing region that leaves the plate."""
    msg, _ = _err(GOOD + "\n[strew]\nx = [-1.0, 0.0]\n", tmp_path)
    assert "strew.x" in msg and "outside the plate" in msg


def test_several_errors_are_all_reported(tmp_path):
    """Report every error of a file at once, not just the first."""
    msg, _ = _err(GOOD.replace("count = 10", "count = -3").replace("dt = 1e-5", "dt = 0"), tmp_path)
    assert "2 errors" in msg and "particles.count" in msg and "simulation.dt" in msg


def test_overrides_are_validated():
    """Apply dotted-key overrides before validation, so a bad override is caught too."""
    s = parse_scene(GOOD, overrides={"particles.count": 7})
    assert s.particles.count == 7
    with pytest.raises(SceneError) as exc:
        parse_scene(GOOD, overrides={"particles.count": -1})
    assert "particles.count" in str(exc.value)
    assert isinstance(warpmag.load_scene("bar_magnet"), warpmag.Scene)


def test_overrides_index_arrays_of_tables():
    """``sources.1.current`` sets the second [[sources]] entry only; a bad index or a name where a
    number belongs is reported with the key and the allowed range."""
    s = load_scene("two_solenoids", overrides={"sources.1.current": 3.0, "particles.shapes.0.a": [0.2e-3, 0.4e-3]})
    assert [x.current for x in s.sources] == [6.0, 3.0] and s.particles.shapes[0].a == (0.2e-3, 0.4e-3)
    assert s.overrides == {"sources.1.current": 3.0, "particles.shapes.0.a": [0.2e-3, 0.4e-3]}
    with pytest.raises(SceneError, match=r"'sources.2.current'.*2 entries \(indices 0 to 1\)"):
        load_scene("two_solenoids", overrides={"sources.2.current": 3.0})
    with pytest.raises(SceneError, match=r"'sources.current'.*array of tables.*'sources.0'"):
        load_scene("two_solenoids", overrides={"sources.current": 3.0})
    with pytest.raises(SceneError, match=r"'sources\[1\].curent': unknown key"):  # caught by validation
        load_scene("two_solenoids", overrides={"sources.1.curent": 3.0})
    assert load_scene("two_solenoids", overrides={"sources[0].current": 2.0}).sources[0].current == 2.0


def test_builtin_scene_fields_are_in_the_expected_range():
    """Build each built-in scene's field: finite, and 0.1 mT to 1 T on the plate's strewing area."""
    import numpy as np

    rng = np.random.default_rng(3)
    for name in scenes.scene_names():
        s = load_scene(name)
        pts = np.column_stack([rng.uniform(*s.strew.x, 50), rng.uniform(*s.strew.y, 50), np.full(50, s.plate_z + 1e-4)])
        b = np.linalg.norm(s.field.field(pts), axis=1)
        assert np.all(np.isfinite(b)), name
        assert np.median(b) > 1e-4 and b.max() < 1.0, (name, np.median(b), b.max())


def test_colliders_validate(tmp_path):
    """Accept the three collider types and reject an unknown type or key with their allowed values."""
    ok = GOOD + '\n[[colliders]]\ntype = "box"\ncenter = [0, 0, 0.002]\ndimensions = [0.01, 0.01, 0.004]\n'
    p = tmp_path / "c.toml"
    p.write_text(ok)
    assert load_scene(p).colliders[0].type == "box"
    msg, _ = _err(GOOD + '\n[[colliders]]\ntype = "cone"\n', tmp_path)
    assert "colliders[0]" in msg and "capsule" in msg and "box" in msg and "collider type" in msg
    msg, _ = _err(GOOD + '\n[[colliders]]\ntype = "capsule"\nstart = [0,0,0]\nend = [0,0,1]\nradius = 1e-3\nlength = 2\n', tmp_path)
    assert "colliders[0].length" in msg and "radius" in msg


def test_scene_format_reference_is_current():
    """Keep docs/scene-format.md equal to the reference generated from the schema."""
    from pathlib import Path

    from warpmag.scene import scene_reference

    doc = Path(__file__).resolve().parents[1] / "docs" / "scene-format.md"
    assert doc.read_text().strip() == scene_reference().strip(), "regenerate: python -m warpmag.scene > docs/scene-format.md"
    for key in ("dt", "youngs_modulus", "far_field", "polarization", "wire_colliders", "observables"):
        assert f"`{key}`" in doc.read_text()


def test_builtin_name_wins_over_a_folder_of_that_name(tmp_path, monkeypatch):
    """Load the built-in scene even when the working folder holds a run folder of that name."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "bar_magnet").mkdir()
    assert load_scene("bar_magnet").name == "bar_magnet"
