"""Property: whatever a scene file holds, loading it either succeeds or raises InputError (one line)."""

import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipeline.errors import InputError
from pipeline.scene import load_scene

scalars = st.one_of(st.none(), st.booleans(), st.integers(-5, 5), st.floats(allow_nan=True, allow_infinity=True),
                    st.text(max_size=8), st.sampled_from(["xmin", "zmax", "static", "float64", "cuda", "1.0e6"]))
values = st.recursive(scalars, lambda c: st.lists(c, max_size=4) | st.dictionaries(
    st.one_of(st.integers(0, 3), st.sampled_from(["E", "nu", "density", "face", "box", "value", "dt", "steps",
                                                  "phantom", "spacing", "fixed", "gravity", "curve", "ramp"])),
    c, max_size=4), max_leaves=12)
sections = st.fixed_dictionaries({}, optional={
    "name": scalars, "volume": values, "materials": values, "boundary": values, "loads": values,
    "solver": values, "output": values, "mesh": values, "initial": values, "void_labels": values})


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(sections)
def test_scene_loader_never_crashes(tmp_path, data):
    path = tmp_path / "scene.yaml"
    path.write_text(yaml.safe_dump(data))
    try:
        load_scene(path)
    except InputError as exc:
        assert "\n" not in str(exc) and str(path) in str(exc)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=200))
def test_scene_loader_on_random_bytes(tmp_path, blob):
    path = tmp_path / "scene.yaml"
    path.write_bytes(blob)
    try:
        load_scene(path)
    except InputError as exc:
        assert "\n" not in str(exc)
