"""Timor interoperability (issue 7): assemblies round-trip through Timor's assembly JSON, and a
Timor modules.json with fields mrrctl does not use loads with a warning."""
import json
import shutil
import warnings

import numpy as np
import pinocchio as pin
import pytest

from shared.core.errors import InputError
from shared.model.assembly import load_assembly
from shared.model.dynamics import pinocchio_model
from shared.model.library import LIBRARIES_ROOT
from shared.model.library_loader import load_library
from shared.model.robot import build_model
from shared.model.timor import from_timor_assembly, to_timor_assembly

RAW = json.loads((LIBRARIES_ROOT / "improv" / "modules.json").read_text())["modules"]


def _connector(module_id, gender):
    m = next(m for m in RAW if m["header"]["ID"] == module_id)
    return next(c["ID"] for b in m["bodies"] for c in b["connectors"] if c["gender"] == gender and c["type"] != "base")


@pytest.mark.parametrize("name", ["paper-1", "paper-4", "paper-6"])
def test_export_names_the_module_chain_with_real_connector_ids(name):
    assembly = load_assembly(name)
    data = to_timor_assembly(assembly)
    assert data["moduleOrder"] == list(assembly.modules)
    ids = assembly.modules
    expected = [[k, _connector(ids[k], "f"), k - 1, _connector(ids[k - 1], "m")] for k in range(1, len(ids))]
    assert data["moduleConnection"] == expected
    assert data["baseConnection"] == [[0, "base", 0]]
    back = from_timor_assembly(json.loads(json.dumps(data)), name, "improv")
    assert back.modules == assembly.modules
    np.testing.assert_array_equal(back.base_pose, assembly.base_pose)


def test_hand_written_timor_assembly_loads_as_the_same_chain():
    # as Timor serializes it: connections may name the existing module first
    data = {"moduleSet": "IMPROV", "moduleOrder": ["1", "21", "4", "22"],
            "moduleConnection": [[0, "base_out", 1, "21_proximal_connector"],
                                 [2, "4_proximal_connector", 1, "21_distal_connector"],
                                 [3, "22_proximal_connector", 2, "4_distal_connector"]],
            "baseConnection": [[0, "base", 0]], "basePose": [np.eye(4).tolist()]}
    assembly = from_timor_assembly(data, "from-timor")
    assert assembly.library == "improv" and assembly.modules == ("1", "21", "4", "22")
    assert build_model(assembly).dof == 4


def test_wrong_connection_is_refused():
    data = to_timor_assembly(load_assembly("paper-1"))
    data["moduleConnection"][1][1] = "4_distal_connector"
    with pytest.raises(InputError, match="moduleConnection"):
        from_timor_assembly(data, "bad", "improv")


def test_modules_json_with_extra_fields_loads_with_a_warning(tmp_path):
    raw = json.loads((LIBRARIES_ROOT / "improv" / "modules.json").read_text())
    raw["modules"][0]["header"]["vendor"] = "somebody"
    raw["modules"][0]["newTopLevelField"] = {"anything": 1}
    raw["modules"][7]["bodies"][1]["material"] = "aluminium"
    raw["modules"][7]["joints"][0]["backlash"] = 0.001
    path = tmp_path / "modules.json"
    path.write_text(json.dumps(raw))
    shutil.copy(LIBRARIES_ROOT / "improv" / "uncertainty.json", tmp_path / "uncertainty.json")
    with pytest.warns(UserWarning) as record:
        library = load_library(str(path))
    text = " ".join(str(w.message) for w in record)
    assert "newTopLevelField" in text and "material" in text and "backlash" in text
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reference = build_model(load_assembly("paper-2"))
        extended = build_model(load_assembly("paper-2"), library)
    q = np.linspace(-1, 1, 6)
    a, b = pinocchio_model(reference), pinocchio_model(extended)
    np.testing.assert_array_equal(pin.crba(a, a.createData(), q), pin.crba(b, b.createData(), q))
