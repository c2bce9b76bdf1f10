"""models/cartpole.xml: every element named, conventions, sensors, bad files."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pytest

from s2r_sysid.errors import S2RError
from s2r_sysid.sim import mujoco_model as mjm

MODEL = mjm.default_model_path()

#: MJCF elements that can carry a name (children of <sensor>/<actuator> are added below).
NAMEABLE = {"body", "joint", "freejoint", "geom", "site", "camera", "light", "material", "texture",
            "mesh", "hfield", "skin", "numeric", "text", "tuple", "key", "tendon", "spatial", "fixed",
            "equality", "pair", "exclude", "frame", "plugin", "flexcomp", "composite"}
NAMED_OBJECTS = ("mjOBJ_BODY", "mjOBJ_JOINT", "mjOBJ_GEOM", "mjOBJ_SITE", "mjOBJ_CAMERA", "mjOBJ_LIGHT",
                 "mjOBJ_MATERIAL", "mjOBJ_TEXTURE", "mjOBJ_MESH", "mjOBJ_SENSOR", "mjOBJ_ACTUATOR",
                 "mjOBJ_NUMERIC", "mjOBJ_TEXT", "mjOBJ_TUPLE", "mjOBJ_TENDON", "mjOBJ_EQUALITY", "mjOBJ_KEY")
COUNTS = {"mjOBJ_BODY": "nbody", "mjOBJ_JOINT": "njnt", "mjOBJ_GEOM": "ngeom", "mjOBJ_SITE": "nsite",
          "mjOBJ_CAMERA": "ncam", "mjOBJ_LIGHT": "nlight", "mjOBJ_MATERIAL": "nmat", "mjOBJ_TEXTURE": "ntex",
          "mjOBJ_MESH": "nmesh", "mjOBJ_SENSOR": "nsensor", "mjOBJ_ACTUATOR": "nu", "mjOBJ_NUMERIC": "nnumeric",
          "mjOBJ_TEXT": "ntext", "mjOBJ_TUPLE": "ntuple", "mjOBJ_TENDON": "ntendon", "mjOBJ_EQUALITY": "neq",
          "mjOBJ_KEY": "nkey"}


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(MODEL))


def test_every_xml_element_is_named():
    root = ET.parse(MODEL).getroot()
    unnamed = []
    for parent_tag in ("sensor", "actuator", "contact", "equality", "tendon", "keyframe"):
        for block in root.iter(parent_tag):
            for child in block:
                if not child.get("name"):
                    unnamed.append(f"<{parent_tag}><{child.tag}>")
    # the <tendon> section and a fixed tendon's <joint> path entries take no name in MJCF
    pathless = {id(c) for f in root.iter("fixed") for c in f} | {id(t) for t in root.findall("tendon")}
    for el in root.iter():
        if el.tag in NAMEABLE and not el.get("name") and id(el) not in pathless:
            unnamed.append(f"<{el.tag}> {dict(el.attrib)}")
    assert not unnamed, f"unnamed MJCF elements: {unnamed}"


def test_every_compiled_object_is_named(model):
    seen = 0
    for obj in NAMED_OBJECTS:
        kind = getattr(mujoco.mjtObj, obj)
        n = getattr(model, COUNTS[obj])
        for i in range(n):
            if obj == "mjOBJ_BODY" and i == 0:
                continue  # the world body
            name = mujoco.mj_id2name(model, kind, i)
            assert name, f"{obj} #{i} has no name"
            seen += 1
    assert seen >= 30
    names = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SENSOR, i) for i in range(model.nsensor)}
    assert {"cart_x", "pole_theta", "cart_x_dot", "pole_theta_dot", "imu_gyro", "imu_accel",
            "range_neg", "range_pos"} <= names


def test_required_elements(model):
    for getter, name in ((model.body, "cart"), (model.body, "pole"), (model.joint, "slider"),
                         (model.joint, "hinge"), (model.actuator, "motor"), (model.site, "imu"),
                         (model.site, "sonar_neg"), (model.site, "sonar_pos")):
        getter(name)  # raises KeyError if missing
    assert model.jnt_type[model.joint("slider").id] == mujoco.mjtJoint.mjJNT_SLIDE
    assert model.jnt_type[model.joint("hinge").id] == mujoco.mjtJoint.mjJNT_HINGE
    assert model.jnt_limited[model.joint("slider").id]
    # +-1.5: room for the stronger direction of motor_asymmetry (logged u is in [-1, 1])
    assert tuple(model.actuator_ctrlrange[0]) == (-1.5, 1.5)


def _data(model, x=0.0, theta=0.0, x_dot=0.0, theta_dot=0.0):
    d = mujoco.MjData(model)
    d.qpos[:] = [x, theta]
    d.qvel[:] = [x_dot, theta_dot]
    mujoco.mj_forward(model, d)
    return d


def test_sign_conventions(model):
    # theta > 0 leans the tip toward +x; theta = pi hangs
    d = _data(model, theta=0.3)
    tip = d.site("pole_tip").xpos
    assert tip[0] > 0 and tip[2] > 0
    assert math.isclose(math.atan2(tip[0], tip[2]), 0.3, abs_tol=1e-9)
    d = _data(model, theta=math.pi)
    assert d.site("pole_tip").xpos[2] < 0
    # x > 0 moves the cart toward +x; u > 0 pushes it there
    d = _data(model, x=0.1)
    assert math.isclose(d.body("cart").xpos[0], 0.1, abs_tol=1e-12)
    d = _data(model)
    d.ctrl[0] = 1.0
    for _ in range(50):
        mujoco.mj_step(model, d)
    assert d.qpos[0] > 0


def test_sensors_read_the_state(model):
    sl = mjm.sensor_slices(model)
    d = _data(model, x=0.1, theta=0.2, x_dot=0.3, theta_dot=-0.4)
    s = d.sensordata
    assert np.allclose(s[sl["cart_x"]], 0.1)
    assert np.allclose(s[sl["pole_theta"]], 0.2)
    assert np.allclose(s[sl["cart_x_dot"]], 0.3)
    assert np.allclose(s[sl["pole_theta_dot"]], -0.4)
    assert np.isclose(s[sl["imu_gyro"]][1], -0.4)  # about the hinge axis (site y)
    # rangefinders: distances from the cart faces to the end stops add up to the gap
    r_neg, r_pos = float(s[sl["range_neg"]][0]), float(s[sl["range_pos"]][0])
    half = mjm.read_track_half_length(model)
    gap = 2 * (half + mjm.STOP_CLEARANCE) - 2 * mjm.CART_HALF_WIDTH
    assert math.isclose(r_neg + r_pos, gap, abs_tol=1e-9)
    assert math.isclose(r_neg - r_pos, 2 * 0.1, abs_tol=1e-9)


def test_track_half_length_moves_limits_and_stops():
    m = mjm.build_model(track_half_length=0.5)
    assert tuple(m.jnt_range[m.joint("slider").id]) == (-0.5, 0.5)
    assert mjm.read_track_half_length(m) == 0.5
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    r_pos = float(d.sensordata[mjm.sensor_slices(m)["range_pos"]][0])
    assert math.isclose(r_pos, 0.5 + mjm.STOP_CLEARANCE - mjm.CART_HALF_WIDTH, abs_tol=1e-9)
    with pytest.raises(S2RError, match="track_half_length"):
        mjm.build_model(track_half_length=50.0)


@pytest.mark.parametrize("text, needle", [
    ("<mujoco><worldbody><body name='cart'></worldbody></mujoco>", "malformed MJCF"),
    ("<mujoco><worldbody><geom type='nonsense'/></worldbody></mujoco>", "malformed MJCF"),
    ("<mujoco><worldbody><body name='cart'><joint name='slider' type='slide'/>"
     "<geom size='0.1'/></body></worldbody></mujoco>", "no body named 'pole'"),
    ("not xml at all", "malformed MJCF"),
])
def test_bad_mjcf_gives_one_line_error(tmp_path, text, needle):
    path = tmp_path / "bad.xml"
    path.write_text(text)
    with pytest.raises(S2RError) as exc:
        mjm.load_spec(path)
    msg = str(exc.value)
    assert "\n" not in msg and needle in msg and str(path) in msg


def test_missing_or_wrong_file(tmp_path):
    with pytest.raises(S2RError, match="not found"):
        mjm.load_spec(tmp_path / "missing.xml")
    other = tmp_path / "model.txt"
    other.write_text("<mujoco/>")
    with pytest.raises(S2RError, match="expected a .xml"):
        mjm.load_spec(other)


def test_cli_reports_bad_model_in_one_line(tmp_path, capsys, monkeypatch):
    from s2r_sysid.cli import main

    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody>")
    monkeypatch.setenv("S2R_MODEL", str(bad))
    rc = main(["demo", "--duration", "0.2"])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert err.startswith("s2r-sysid: error:") and "malformed MJCF" in err and len(err.splitlines()) == 1


def test_shipped_model_is_package_data():
    """An installed (non-editable) wheel must carry the model: it lives in the package
    (``s2r_sysid/data``, matched by pyproject's package-data) and is found through
    ``importlib.resources``; ``models/cartpole.xml`` of a checkout is the user-facing copy:
    a real file (a symlink is lost in a wheel or an sdist), byte for byte the same."""
    import fnmatch
    from importlib import resources
    from pathlib import Path

    tomllib = pytest.importorskip("tomllib", reason="tomllib needs Python 3.11")
    import s2r_sysid

    pkg = Path(s2r_sysid.__file__).resolve().parent
    path = mjm.default_model_path().resolve()
    assert path.is_file() and pkg in path.parents
    assert path == Path(str(resources.files("s2r_sysid") / "data" / "cartpole.xml")).resolve()
    patterns = tomllib.loads((pkg.parent / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    rel = path.relative_to(pkg).as_posix()
    assert any(fnmatch.fnmatch(rel, pat) for pat in patterns["s2r_sysid"]), rel
    for schema in (pkg / "logio" / "schemas").glob("*.json"):  # read at run time too
        assert any(fnmatch.fnmatch(schema.relative_to(pkg).as_posix(), pat) for pat in patterns["s2r_sysid"])
    checkout = pkg.parent / "models" / "cartpole.xml"
    assert not checkout.is_symlink()
    assert checkout.read_bytes() == path.read_bytes(), "models/cartpole.xml differs from s2r_sysid/data/cartpole.xml"


def test_model_path_override(monkeypatch, tmp_path):
    other = tmp_path / "mine.xml"
    monkeypatch.setenv("S2R_MODEL", str(other))
    assert mjm.default_model_path() == other
    monkeypatch.delenv("S2R_MODEL")
    assert mjm.default_model_path().name == "cartpole.xml"
