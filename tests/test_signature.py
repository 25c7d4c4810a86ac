"""The fault signature matrix, derived from the residual definitions, against the paper's corrected Table 2."""

from __future__ import annotations

import numpy as np
import pytest

from ecu_fdi.contract.names import CHANNELS, COMPONENTS, RESIDUALS
from ecu_fdi.core.calibration import load_calibration
from ecu_fdi.core.signature import (
    DETECTABLE,
    FSM,
    ISOLABLE,
    RESIDUAL_DEFS,
    WARP,
    WARP_COMBINATIONS,
    candidate_sets,
    columns_matching,
    fault_signature_matrix,
    inputs_of,
    signature_of,
)

# The paper's Table 2, corrected (docs/method.md#fault-signature-matrix): fault -> Res1..Res7,
# Mb (detectable), Ib (isolable). Typed in from the page, not computed.
PAPER_TABLE = {
    "Ks1": (1, 0, 0, 0, 0, 0, 0, 1, 1),
    "Ks2": (0, 1, 0, 0, 0, 0, 0, 1, 1),
    "Ks3": (0, 0, 1, 0, 0, 0, 0, 1, 1),
    "Ks4": (0, 0, 0, 1, 0, 0, 0, 1, 1),
    "Bs1": (0, 0, 0, 0, 1, 1, 1, 1, 1),
    "Bs2": (0, 0, 0, 0, 1, 0, 0, 1, 1),
    "Bs3": (0, 0, 0, 0, 0, 1, 0, 1, 1),
    "Bs4": (0, 0, 0, 0, 0, 0, 1, 1, 1),
}


def test_fsm_equals_reading_table():
    assert FSM.shape == (len(RESIDUALS), len(COMPONENTS)) and FSM.dtype == bool
    for k, comp in enumerate(COMPONENTS):
        row = PAPER_TABLE[comp]
        assert tuple(int(b) for b in FSM[:, k]) == row[:7], comp
        assert int(DETECTABLE[k]) == row[7], comp
        assert int(ISOLABLE[k]) == row[8], comp


def test_every_single_fault_is_detectable_and_isolable():
    assert DETECTABLE.all()
    assert ISOLABLE.all()
    for k, comp in enumerate(COMPONENTS):
        assert columns_matching(FSM[:, k]) == [comp]


def test_fsm_is_read_only():
    with pytest.raises(ValueError):
        FSM[0, 0] = False


def test_bs1_alone_and_bs1_with_bs2_share_a_signature():
    assert np.array_equal(signature_of(["Bs1"]), signature_of(["Bs1", "Bs2"]))
    sets = candidate_sets(signature_of(["Bs1", "Bs2"]))
    assert ("Bs1",) in sets and ("Bs1", "Bs2") in sets
    # the other pairs with Bs1 hide behind it too; nothing else fires all three damper residuals
    assert sets == [("Bs1",), ("Bs1", "Bs2"), ("Bs1", "Bs3"), ("Bs1", "Bs4")]


def test_double_spring_faults_are_unambiguous():
    sig = signature_of(["Ks1", "Ks3"])
    assert columns_matching(sig) == []
    assert candidate_sets(sig) == [("Ks1", "Ks3")]


def test_no_fault_matches_the_quiet_signature():
    assert columns_matching(np.zeros(7, dtype=bool)) == []
    assert candidate_sets(np.zeros(7, dtype=bool)) == []


def test_bad_signature_shape_and_component_are_errors():
    with pytest.raises(ValueError, match="expected 7 residual flags"):
        columns_matching([1, 0, 0])
    with pytest.raises(ValueError, match="expected a component"):
        signature_of(["Kt1"])


def test_damper_combinations_cancel_the_warp():
    """Each damper residual is a combination of ResA..D orthogonal to the warp [1, -1, -1, 1]."""
    warp = np.asarray(WARP)
    for name, coeff in WARP_COMBINATIONS.items():
        assert float(np.dot(coeff, warp)) == 0.0, name
    # and the warp spans the null space of the corner-force map of the default vehicle
    nominal = load_calibration().vehicle
    xy = np.array(nominal.corner_xy)
    M = np.vstack([np.ones(4), xy[:, 1], -xy[:, 0]])
    assert np.linalg.matrix_rank(M) == 3
    np.testing.assert_allclose(M @ warp, 0.0, atol=1e-12)
    # three independent warp-free combinations: the whole orthogonal complement is used
    C = np.array(list(WARP_COMBINATIONS.values()))
    assert np.linalg.matrix_rank(C) == 3


def test_definitions_name_known_channels_and_differentiate_a_subset():
    for rd in RESIDUAL_DEFS:
        assert set(rd.channels) <= set(CHANNELS), rd.name
        assert set(rd.derivative_channels) <= set(rd.channels), rd.name
    assert [rd.name for rd in RESIDUAL_DEFS] == list(RESIDUALS)
    assert inputs_of("Res5").components == ("Bs1", "Bs2")
    assert "SpringForce_FR" not in inputs_of("Res6").channels
    with pytest.raises(ValueError, match="expected one of"):
        inputs_of("Res8")


def test_body_mass_error_has_the_bs1_signature():
    """A nominal body-parameter error enters only the damper residuals, structurally like Bs1.

    This is why model-uncertainty thresholds on Res5..7 must cover the body parameters
    (payload): a wrong mass is not isolable from a Bs1 fault by the signature alone.
    """
    col = fault_signature_matrix(("m", "Ixx", "Iyy"))
    for k in range(col.shape[1]):
        assert np.array_equal(col[:, k], FSM[:, COMPONENTS.index("Bs1")])
    # geometry enters every residual (the corner speeds and pinv(M))
    assert fault_signature_matrix(("a",))[:, 0].tolist() == [1, 1, 0, 0, 1, 1, 1]
