"""``mrrctl model`` (issue 2, must-shows 5 and 6): the JSON report and exports against independent
data (the raw module files, MuJoCo, the Panda check value), and bad input -> an error naming the
fault, exit code != 0, and no file written."""
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from cli.main import main
from shared.model.urdf import load_urdf

pytestmark = pytest.mark.filterwarnings("ignore:.*triangle inequality:UserWarning")

ROOT = Path(__file__).resolve().parents[1]
IMPROV = ROOT / "deploy" / "libraries" / "improv"
# check value of the Gaz et al. 2019 parameters, g = 9.80665, no rotor inertia, no friction
PANDA_GRAVITY_AT_ZERO = (0.0, -3.433259, 0.0, -3.256112, 0.0, 1.693638, 0.0)


def _cli(*args):
    """The real command in a fresh interpreter."""
    return subprocess.run([sys.executable, "-c", "import sys; from cli import main; sys.exit(main())",
                           *map(str, args)], cwd=ROOT, capture_output=True, text=True, timeout=300)


def _run(capsys, *args):
    rc = main(["model", *map(str, args)])
    out, err = capsys.readouterr()
    return rc, out, err


def _raw_improv():
    return {str(m["header"]["ID"]): m for m in json.loads((IMPROV / "modules.json").read_text())["modules"]}


# --- must-show 5 and the report -----------------------------------------------------------------
def test_panda_gravity_torque_at_zero_via_the_cli():
    result = _cli("model", "panda", "--json", "--q", "0,0,0,0,0,0,0")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)  # exactly one JSON object on stdout
    assert report["dof"] == 7
    np.testing.assert_allclose(report["gravity_torque"], PANDA_GRAVITY_AT_ZERO, rtol=0, atol=1e-6)


def test_json_report_matches_the_module_file(capsys):
    rc, out, _ = _run(capsys, "paper-5", "--json")
    assert rc == 0
    r = json.loads(out)
    raw = _raw_improv()
    modules = ["1", "21", "4", "22", "8", "5", "23", "16"]
    assert r["modules"] == modules and r["dof"] == 6
    assert r["total_mass_kg"] == pytest.approx(math.fsum(b["mass"] for m in modules for b in raw[m]["bodies"]),
                                               abs=1e-12)
    raw_joints = [j for m in modules for j in raw[m]["joints"]]
    assert r["joint_names"] == [j["ID"] for j in raw_joints]
    for joint, rj in zip(r["joints"], raw_joints):
        lo, nom, hi = joint["armature_kgm2"]
        assert nom == pytest.approx(rj["gearRatio"] ** 2 * rj["motorInertia"], rel=1e-15)
        assert lo == pytest.approx(0.95 * nom, rel=1e-12) and hi == pytest.approx(1.05 * nom, rel=1e-12)
        assert joint["friction"]["kind"] == "viscous_coulomb"
        lo, nom, hi = joint["friction"]["params"]["viscous"]
        assert nom == rj["frictionViscous"] and lo < nom < hi
        assert joint["limits"]["position_upper_rad"] == rj["limits"]["positionUpper"]
        assert joint["limits"]["torque_rate_Nm_s"] is None  # unlimited, written as null
    # link 2 (after 21_joint_2) is 21_body_3 + module 4 + 22_body_1: 0 + 1.62 + 0 kg
    lo, nom, hi = r["links"][1]["mass_kg"]
    assert nom == pytest.approx(raw["4"]["bodies"][0]["mass"]) and lo < nom < hi
    for link in r["links"]:
        lo, nom, hi = link["mass_kg"]
        assert lo <= nom <= hi
        assert all(lo <= nom <= hi for lo, nom, hi in link["com_m"])
        assert set(link["standard_parameters"]) == {"m", "mcx", "mcy", "mcz", "Ixx", "Ixy", "Iyy", "Ixz", "Iyz", "Izz"}
    assert "gravity_torque" not in r  # only with --q


def test_gravity_torque_and_mass_matrix_agree_with_mujoco(capsys, tmp_path):
    q = [0.3, -0.7, 1.1, 0.4, -0.9, 0.2]
    rc, out, _ = _run(capsys, "paper-5", "--json", "--q", ",".join(map(str, q)), "--mjcf", tmp_path / "p5.xml")
    assert rc == 0
    r = json.loads(out)
    mj = mujoco.MjModel.from_xml_path(str(tmp_path / "p5.xml"))
    md = mujoco.MjData(mj)
    md.qpos[:] = q
    mujoco.mj_forward(mj, md)
    M = np.zeros((mj.nv, mj.nv))
    mujoco.mj_fullM(mj, md, M)
    np.testing.assert_allclose(r["mass_matrix"], M, rtol=0, atol=1e-9)  # armature included in both
    np.testing.assert_allclose(r["gravity_torque"], md.qfrc_bias, rtol=0, atol=1e-9)  # zero velocity
    assert r["written"] == {"mjcf": str(tmp_path / "p5.xml")}


def test_urdf_export_through_the_cli(capsys, tmp_path):
    q = [0.1, 0.2, -0.3, 0.4]
    rc, out, _ = _run(capsys, "paper-1", "--json", f"--q={','.join(map(str, q))}", "--urdf", tmp_path / "p1.urdf")
    assert rc == 0
    pm = load_urdf(tmp_path / "p1.urdf")
    M = pin.crba(pm, pm.createData(), np.array(q))
    np.testing.assert_allclose(np.triu(M) + np.triu(M, 1).T, json.loads(out)["mass_matrix"], rtol=0, atol=1e-12)


def test_readable_table(capsys):
    rc, out, _ = _run(capsys, "panda", "--q", "0,0,0,0,0,0,0")
    assert rc == 0
    for text in ("panda: 7 joints", "total mass 16.0621 kg", "panda_joint7", "sigmoid", "gravity torque",
                 "-3.43326", "mass matrix"):
        assert text in out
    with pytest.raises(json.JSONDecodeError):
        json.loads(out)


def test_the_design_and_its_verdicts_in_the_table_and_the_json(capsys, tmp_path):
    """mu, kappa_max coupled and decoupled, the sampled-loop margin and the bound; the Panda at the default
    settings (500 Hz, the IMPROV noise band) is refused, at its scenario's settings designed."""
    rc, out, _ = _run(capsys, "paper-5")
    assert rc == 0 and "coupling mu" in out and "(decoupled, III.C)" in out and "gain margin" in out
    assert "ultimate bound" in out and "the paper's formula (eq. 22)" in out
    rc, out, _ = _run(capsys, "panda", "--json")
    refused = json.loads(out)["design"]["refused"]
    assert refused["where"] == "control.allow_kappa_over_cap" and "kappa_max" in refused["reason"]
    settings = tmp_path / "panda.json"
    settings.write_text(json.dumps(json.loads((ROOT / "deploy" / "scenarios" / "panda.json").read_text())["control"]))
    rc, out, _ = _run(capsys, "panda", "--json", "--settings", settings)
    g = json.loads(out)["design"]["guarantee"]
    assert g["kappa_max"] == pytest.approx(g["kappa_max_decoupled"] / g["mu"]) and g["mu"] > 5
    assert g["sampled"]["stable"] and g["sampled"]["gain_margin"] >= 2.0
    assert set(g["sampled"]["spectral_radius"]) == {"delay_0", "delay_1"}


def test_model_error_mjcf_holds_the_true_parameters(capsys, tmp_path):
    spec = tmp_path / "sec4.json"
    spec.write_text(json.dumps({"mass": 0.04, "inertia": 0.04, "com": 0.02, "friction": 0.08}))
    rc, out, _ = _run(capsys, "paper-5", "--json", "--mjcf", tmp_path / "true.xml", "--model-error", spec, "--seed", 4)
    assert rc == 0
    text = (tmp_path / "true.xml").read_text()
    assert "model-error spec sec4.json" in text and "seed 4" in text and '"mass": 0.04' in text
    nominal = json.loads(out)
    mj = mujoco.MjModel.from_xml_string(text)
    raw_joints = [j for m in nominal["modules"] for j in _raw_improv()[m]["joints"]]
    for i, link in enumerate(nominal["links"]):
        assert mj.body(f"link{i + 1}").mass[0] == pytest.approx(1.04 * link["mass_kg"][1], rel=1e-12)
    np.testing.assert_allclose(mj.dof_damping, [1.08 * j["frictionViscous"] for j in raw_joints], rtol=1e-12)
    np.testing.assert_allclose(mj.dof_frictionloss, [1.08 * j["frictionCoulomb"] for j in raw_joints], rtol=1e-12)


def test_model_error_uniform_draw_depends_on_the_seed(capsys, tmp_path):
    spec = tmp_path / "sec5.json"
    spec.write_text(json.dumps({"mass": 0.05, "inertia": 0.05, "com": 0.025, "friction": 0.08, "mode": "uniform"}))
    texts = []
    for k, seed in enumerate([1, 1, 2]):
        assert _run(capsys, "panda", "--mjcf", tmp_path / f"{k}.xml", "--model-error", spec, "--seed", seed)[0] == 0
        texts.append((tmp_path / f"{k}.xml").read_text())
    assert texts[0] == texts[1] != texts[2]


# --- must-show 6: bad input ---------------------------------------------------------------------
def _library_copy(tmp_path, edit=None, uncertainty=None) -> str:
    """A copy of the IMPROV library in tmp_path/lib with ``edit(modules_by_id)`` applied."""
    lib = tmp_path / "lib"
    lib.mkdir()
    for name in ("library.json", "modules.json", "uncertainty.json", "LICENSE"):
        shutil.copy(IMPROV / name, lib / name)
    if edit is not None:
        data = json.loads((lib / "modules.json").read_text())
        edit({str(m["header"]["ID"]): m for m in data["modules"]})
        (lib / "modules.json").write_text(json.dumps(data))
    if uncertainty is not None:
        data = json.loads((lib / "uncertainty.json").read_text())
        data.update(uncertainty)
        (lib / "uncertainty.json").write_text(json.dumps(data))
    return "./lib"


def _set(module_id, *path_and_value):
    *path, value = path_and_value

    def edit(modules):
        target = modules[module_id]
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value
    return edit


SHEAR = [[1.0, 0.3, 0.0, 0.0], [0.0, 1.0, 0.0, -0.35], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
PAPER_1 = ["1", "21", "4", "22"]
KNOWN_IDS = ", ".join(sorted(_raw_improv(), key=int))
BAD = {  # case: (modules, library edit, uncertainty override, assembly extras, message fragments)
    "unknown module": (["1", "21", "999"], None, None, {},
                       ["assembly.modules[2]", "unknown module ID '999'", f"known IDs: {KNOWN_IDS}"]),
    "first not a base": (["21", "4", "22"], None, None, {}, ["assembly.modules[0]", "first module is not a base"]),
    "module after the end effector": (["1", "21", "4", "22", "5", "23", "16", "4"], None, None, {},
                                      ["assembly.modules[7]", "connector mismatch", "module '16'", "type 'eef'"]),
    "connector size mismatch": (PAPER_1, _set("4", "bodies", 0, "connectors", 1, "size", [2]), None, {},
                                ["assembly.modules[2]", "connector mismatch", "size [2]"]),
    "no female connector": (PAPER_1, _set("4", "bodies", 0, "connectors", 1, "gender", "m"), None, {},
                            ["module '4'", "no proximal (female) connector"]),
    "no joint": (["1", "4"], None, None, {}, ["assembly.modules", "has no joint"]),
    "negative mass": (PAPER_1, _set("4", "bodies", 0, "mass", -1.62), None, {},
                      ["module '4' body '4'.mass", "-1.62"]),
    "NaN mass": (PAPER_1, _set("4", "bodies", 0, "mass", float("nan")), None, {}, ["module '4' body '4'.mass", "nan"]),
    "base pose scaled": (PAPER_1, None, None, {"base_pose": np.diag([2.0, 1, 1, 1]).tolist()},
                         ["assembly.base_pose", "not a rotation"]),
    "base pose reflected": (PAPER_1, None, None, {"base_pose": np.diag([1.0, 1, -1, 1]).tolist()},
                            ["assembly.base_pose", "not a rotation"]),
    "connector pose sheared": (PAPER_1, _set("4", "bodies", 0, "connectors", 0, "pose", SHEAR), None, {},
                               ["module '4' body '4' connector '4_distal_connector'.pose", "not a rotation"]),
    "joint limits inverted": (PAPER_1, _set("21", "joints", 0, "limits", "positionLower", 3.0), None, {},
                              ["module '21' joint '21_joint_1'.limits", "positionLower 3.0 above positionUpper"]),
    "absolute bound inverted": (PAPER_1, None, {"modules": {"21": {"absolute": {"21_body_2.mass": [4.0, 3.8]}}}}, {},
                                ["'21'", "21_body_2.mass", "lower bound 4.0 above upper bound 3.8"]),
    "negative principal moment": (PAPER_1, _set("4", "bodies", 0, "inertia", np.diag([-0.01, 0.02, 0.02]).tolist()),
                                  None, {}, ["module '4' body '4'.inertia", "negative principal moment"]),
    "merged link violates the triangle inequality": (
        PAPER_1, _set("22", "bodies", 1, "inertia", np.diag([0.001, 0.001, 0.01]).tolist()), None, {},
        ["link 3 (after joint '22_joint_1', module '22') merged inertia", "triangle inequality"]),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_names_the_fault_and_writes_nothing(case, capsys, tmp_path):
    modules, edit, uncertainty, extra, fragments = BAD[case]
    library = _library_copy(tmp_path, edit, uncertainty) if edit or uncertainty else "improv"
    assembly = tmp_path / "assembly.json"
    assembly.write_text(json.dumps({"name": "bad", "library": library, "modules": modules, **extra}))
    out = tmp_path / "out"
    out.mkdir()
    rc, stdout, err = _run(capsys, assembly, "--json", "--q", "0,0,0,0", "--urdf", out / "r.urdf", "--mjcf", out / "r.xml")
    assert rc == 2
    assert stdout == ""
    for fragment in fragments:
        assert fragment in err
    assert list(out.iterdir()) == []


def test_body_level_triangle_violation_only_warns(capsys, tmp_path):
    """The body is accepted with a warning (IMPROV module '7' is such a body); its merged link is
    what must be physical (the case above)."""
    library = _library_copy(tmp_path, _set("22", "bodies", 1, "inertia", np.diag([0.001, 0.001, 0.01]).tolist()))
    assembly = tmp_path / "assembly.json"
    assembly.write_text(json.dumps({"name": "bad", "library": library, "modules": PAPER_1}))
    with pytest.warns(UserWarning, match=r"module '22' body '22_body_2'.inertia.*triangle"):
        assert _run(capsys, assembly)[0] == 2


@pytest.mark.parametrize("q, fragment", [("0,0,0", "expected 4 values (one per joint), got 3"),
                                         ("0,x,0,0", "not a comma-separated list of numbers"),
                                         ("0,nan,0,0", "must be finite"), ("", "not a comma-separated")])
def test_bad_q_names_q(q, fragment, capsys, tmp_path):
    rc, _, err = _run(capsys, "paper-1", f"--q={q}", "--urdf", tmp_path / "r.urdf")
    assert rc == 2
    assert "--q" in err and fragment in err
    assert list(tmp_path.iterdir()) == []


def test_bad_q_exit_code_of_the_real_command(tmp_path):
    result = _cli("model", "panda", "--json", "--q", "1,2", "--mjcf", tmp_path / "p.xml")
    assert result.returncode == 2
    assert result.stdout == "" and "--q" in result.stderr and "expected 7 values" in result.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("args, fragment", [
    (["--model-error", "SPEC"], "needs --mjcf"),
    (["--mjcf", "OUT", "--model-error", "SPEC"], "--seed"),
    (["--mjcf", "OUT", "--seed", "3"], "--seed: only used with --model-error"),
    (["--mjcf", "OUT", "--model-error", "SPEC", "--seed", "-1"], "--seed: must be a non-negative integer"),
    (["--mjcf", "OUT", "--model-error", "BADSPEC", "--seed", "1"], "unknown field(s) ['masses']"),
    (["--mjcf", "OUT", "--model-error", "MISSING", "--seed", "1"], "--model-error: cannot read"),
    (["--urdf", "OUT", "--mjcf", "OUT"], "--mjcf: same file as --urdf"),
])
def test_bad_model_error_options(args, fragment, capsys, tmp_path):
    spec, bad = tmp_path / "spec.json", tmp_path / "bad.json"
    spec.write_text(json.dumps({"mass": 0.04}))
    bad.write_text(json.dumps({"masses": 0.04}))
    out = tmp_path / "out"
    out.mkdir()
    names = {"SPEC": spec, "BADSPEC": bad, "MISSING": tmp_path / "missing.json", "OUT": out / "r.xml"}
    rc, _, err = _run(capsys, "paper-5", *[names.get(a, a) for a in args])
    assert rc == 2 and fragment in err
    assert list(out.iterdir()) == []


def test_unwritable_output_writes_no_other_file(capsys, tmp_path):
    rc, _, err = _run(capsys, "paper-2", "--urdf", tmp_path / "ok.urdf", "--mjcf", tmp_path / "missing" / "r.xml")
    assert rc == 2 and "--mjcf: cannot write" in err
    assert list(tmp_path.iterdir()) == []  # neither the URDF nor its temporary file
