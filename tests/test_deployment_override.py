"""A stored uncertainty override travels in the deployment message and bounds the model of every
receiver (issue 6: libraries' uncertainty overrides are part of what a deployment is): the one
parser ``shared.runtime.deployment.deployment_spec`` and the controller's ``build_deployment``."""
from dataclasses import replace

import numpy as np
import pytest

from shared.core.errors import InputError
from shared.model.assembly import load_assembly
from shared.runtime.deployment import build_deployment, deployment_spec, designed
from shared.wire.messages import DeploymentMsg, decode, encode

pytestmark = pytest.mark.filterwarnings("ignore:.*triangle inequality")


def _message(uncertainty):
    return DeploymentMsg(id="d1", assembly=load_assembly("paper-2").to_dict(), settings={"mc_samples": 50},
                         uncertainty=uncertainty)


def _received(uncertainty):
    return deployment_spec(decode(encode(_message(uncertainty)), DeploymentMsg))


def test_override_round_trips_and_an_absent_field_means_the_library_bounds():
    spec = {"relative": {"mass": 0.2, "inertia": 0.1}}
    assert decode(encode(_message(spec)), DeploymentMsg).uncertainty == spec
    assert decode(encode(_message(None)), DeploymentMsg).uncertainty is None


def test_every_receiver_builds_its_bounds_from_the_override():
    shipped, widened = _received(None), _received({"relative": {"mass": 0.2}})
    # the controller's deployment (designed by it, or from the publisher's design) has the same model
    for spec in (shipped, widened):
        assert build_deployment(spec).model.mass.box.hi.tolist() == spec.model.mass.box.hi.tolist()
        _, design = designed(spec)
        with_design = deployment_spec(decode(encode(replace(spec.msg, design=design)), DeploymentMsg))
        assert build_deployment(with_design).model.mass.box.hi.tolist() == spec.model.mass.box.hi.tolist()
    shipped, widened = shipped.model, widened.model
    m = shipped.mass.nominal
    np.testing.assert_allclose(shipped.mass.box.hi, 1.05 * m, rtol=1e-12)  # deploy/libraries/improv: 5 %
    np.testing.assert_allclose(widened.mass.box.hi, 1.2 * m, rtol=1e-12)
    # the override replaces the whole side file: classes it leaves out are exact
    np.testing.assert_allclose(shipped.armature.box.hi, 1.05 * shipped.armature.nominal, rtol=1e-12)
    np.testing.assert_allclose(widened.armature.box.hi, widened.armature.nominal, rtol=1e-12)


def test_the_override_is_an_input_of_the_design_digest():
    assert _received(None).digest != _received({"relative": {"mass": 0.2}}).digest
    # a design made with the shipped bounds is refused by a receiver told of the override
    _, design = designed(_received(None))
    msg = replace(_message({"relative": {"mass": 0.2}}), design=design)
    with pytest.raises(InputError, match="design.digest"):
        build_deployment(deployment_spec(msg))


def test_a_bad_override_is_refused_naming_the_field():
    with pytest.raises(InputError, match="relative.mass"):
        deployment_spec(_message({"relative": {"mass": -1.0}}))
