"""The extended fault signature matrix (components and sensors), checked three ways.

* by hand: the component columns are the paper's corrected Table 2 (``tests/test_signature.py``
  types it in) and a few sensor columns are worked out here from docs/method.md#residuals;
* by the residual code: which residuals of ``residuals_exact`` move when one channel's
  value (an offset) or its derivative (a drift) is perturbed at a generic operating point;
* by a peer: Frisk's Fault Diagnosis Toolbox (PyPI ``faultdiagnosistoolbox``) derives
  detectability and isolability from a structural model of the same physics, written
  below from docs/method.md and not from ``ResidualDef``. Every pair on which it and our
  seven residuals disagree must differ in the documented direction (the toolbox finds
  more: it considers every residual the structure allows) with its reason in
  :data:`TOOLBOX_DIFFERENCES`.

docs/method.md#structural-analysis-and-sensor-faults holds the tables; the tests below
check them against the code.
"""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from ecu_fdi.contract.names import CHANNELS, COMPONENTS, CORNERS, RESIDUALS
from ecu_fdi.core.calibration import load_calibration
from ecu_fdi.core.residuals import DERIVATIVE_KEYS, corner_force_map, damper_combinations, residuals_exact
from ecu_fdi.core.signature import FSM, ISOLABLE, RESIDUAL_DEFS, signature_of
from ecu_fdi.core.structure import (
    EXTENDED_FSM,
    FAULTS,
    OFFSET_AMBIGUITIES_EXONERATED,
    OFFSET_FSM,
    SENSOR_AMBIGUITIES,
    SENSOR_AMBIGUITIES_EXONERATED,
    SENSORS,
    SensorAmbiguity,
    candidates_of,
    detectable,
    extended_signature_matrix,
    isolability,
    isolable,
)
from ecu_fdi.core.structure import NUMERICAL_ZEROS as structure_zeros

DOC = (Path(__file__).resolve().parent.parent / "docs" / "method.md").read_text()
SECTION = "## Structural analysis and sensor faults"

#: Channels that enter only the damper residuals (through the body DBG).
BODY_ONLY = ("BodyVx", "BodyVy", "BodyRateZ", "BodyRoll", "BodyPitch", *(f"MotorTorque_{c}" for c in CORNERS))
#: Channels in every residual: the corner speeds Z_i = vz + y_i wx - x_i wy.
CORNER_SPEED = ("BodyVz", "BodyRateX", "BodyRateY")


def rows(fsm: np.ndarray, fault: str) -> list[int]:
    """Residual numbers (1..7) in the column of ``fault``."""
    return [j + 1 for j in np.flatnonzero(fsm[:, FAULTS.index(fault)])]


# -- the derived matrix, by hand ---------------------------------------------------------


def test_component_columns_are_the_fsm_and_every_channel_is_a_sensor_column():
    assert SENSORS == CHANNELS  # every channel the ECU reads feeds some residual
    assert FAULTS == (*COMPONENTS, *CHANNELS)
    assert EXTENDED_FSM.shape == OFFSET_FSM.shape == (len(RESIDUALS), 28)
    np.testing.assert_array_equal(EXTENDED_FSM[:, :8], FSM)  # the paper's corrected Table 2 (test_signature.py)
    np.testing.assert_array_equal(OFFSET_FSM[:, :8], FSM)
    with pytest.raises(ValueError):
        EXTENDED_FSM[0, 0] = False
    with pytest.raises(ValueError, match="expected 'any' or 'offset'"):
        extended_signature_matrix("gain")


def test_sensor_columns_worked_out_by_hand():
    # Res2 = (1/Ks2) dFs2/dt - v2 reads SpringForce_FR only through its derivative; ResB = F'_2 - Fs2 - Bs2 v2
    # reads its value, and ResB is in Res5 only
    assert rows(EXTENDED_FSM, "SpringForce_FR") == [2, 5]
    assert rows(OFFSET_FSM, "SpringForce_FR") == [5]
    assert rows(OFFSET_FSM, "SpringForce_FL") == [5, 6, 7]  # ResA is in all three damper residuals
    # v3 = mu3 - Z3 as a value: in Res3 and in ResC (Res6), offset or not
    assert rows(EXTENDED_FSM, "WheelSpeedZ_RL") == rows(OFFSET_FSM, "WheelSpeedZ_RL") == [3, 6]
    # the corner speeds hold vz, wx, wy: every residual
    for ch in CORNER_SPEED:
        assert rows(EXTENDED_FSM, ch) == rows(OFFSET_FSM, ch) == [1, 2, 3, 4, 5, 6, 7], ch
    # the body DBG alone: the damper residuals, Bs1's column
    for ch in BODY_ONLY:
        assert rows(EXTENDED_FSM, ch) == rows(OFFSET_FSM, ch) == [5, 6, 7], ch


def test_derivative_only_channels_are_differentiated_ones():
    for rd in RESIDUAL_DEFS:
        assert set(rd.derivative_only) <= set(rd.derivative_channels), rd.name
        assert set(rd.value_channels) | set(rd.derivative_only) == set(rd.channels), rd.name
    assert [rd.derivative_only for rd in RESIDUAL_DEFS[:4]] == [(f"SpringForce_{c}",) for c in CORNERS]
    assert all(rd.derivative_only == () for rd in RESIDUAL_DEFS[4:])  # every body channel is also a value there


def test_isolability_with_and_without_exoneration():
    # with exoneration (distinct columns) it is signature.ISOLABLE; without, the dampers behind Bs1 are not
    np.testing.assert_array_equal(isolable(FSM, exoneration=True), ISOLABLE)
    assert isolable(FSM).tolist() == [True] * 5 + [False] * 3
    iso = isolability(FSM)
    bs = {c: COMPONENTS.index(c) for c in COMPONENTS}
    assert iso[bs["Bs1"], bs["Bs2"]] and not iso[bs["Bs2"], bs["Bs1"]]  # Res6 sees Bs1 and not Bs2; Res5 sees both
    assert not np.diag(iso).any()
    # an undetectable fault is isolable from nothing, either way
    toy = np.array([[1, 0, 1], [0, 0, 1]], dtype=bool)
    assert isolability(toy).tolist() == [[False, True, False], [False, False, False], [True, True, False]]
    assert isolability(toy, exoneration=True).tolist() == [
        [False, True, True],
        [False, False, False],
        [True, True, False],
    ]
    assert detectable(toy).tolist() == [True, False, True]


def test_every_sensor_fault_is_detectable_an_offset_too():
    assert detectable(EXTENDED_FSM).all()
    assert detectable(OFFSET_FSM).all()
    # but a spring-force offset is invisible to the spring residuals: only the damper residuals see it
    for i, c in enumerate(CORNERS):
        assert not OFFSET_FSM[i, FAULTS.index(f"SpringForce_{c}")]


def test_sensor_faults_not_isolable_from_components():
    # with exoneration (the isolator's column matching) only equal columns stay ambiguous: the body channels
    # have Bs1's column
    assert SENSOR_AMBIGUITIES_EXONERATED == tuple(SensorAmbiguity(ch, ("Bs1",), ("Bs1",)) for ch in BODY_ONLY)
    # a spring-force offset has the column of its corner's damper
    offsets = {a.sensor: a.mistaken_for for a in OFFSET_AMBIGUITIES_EXONERATED}
    for k, c in enumerate(CORNERS):
        assert offsets[f"SpringForce_{c}"] == (f"Bs{k + 1}",)
    assert candidates_of("SpringForce_FR", OFFSET_FSM, exoneration=True) == ("Bs2",)
    # without exoneration a fault whose column lies within the sensor's leaves the sensor a candidate
    by = {a.sensor: a for a in SENSOR_AMBIGUITIES}
    assert by["SpringForce_FR"] == SensorAmbiguity("SpringForce_FR", (), ("Ks2", "Bs2"))
    assert by["BodyVz"].suspected_with == COMPONENTS
    assert by["MotorTorque_RL"] == SensorAmbiguity("MotorTorque_RL", ("Bs1",), ("Bs1", "Bs2", "Bs3", "Bs4"))
    assert candidates_of("Ks3") == ("SpringForce_RL", "WheelSpeedZ_RL", *CORNER_SPEED)
    # a double fault can share a sensor's column: Ks_i + Bs_i is corner i's sensors
    for k, c in enumerate(CORNERS, start=1):
        np.testing.assert_array_equal(
            signature_of([f"Ks{k}", f"Bs{k}"]), EXTENDED_FSM[:, FAULTS.index(f"SpringForce_{c}")]
        )


# -- the derived matrix against the residual code ----------------------------------------

#: Entries where the structure says "may respond" and the code's weight is exactly 0, with the reason.
NUMERICAL_ZEROS = {
    ("Res6", f"MotorTorque_{c}"): "the pitch moment Ty' (the only place of the motor torques) distributes as "
    "x_i - mean(x) by axle, so the left side FL + RL gets none of it, for any rectangular corner layout"
    for c in CORNERS
}


def _moved(nominal, sig, der, key: str, which: str) -> np.ndarray:
    """Residuals that move when channel ``key``'s value (or its derivative) is perturbed."""
    r0 = residuals_exact(sig, der, nominal)
    s, d = dict(sig), dict(der)
    (s if which == "value" else d)[key] += 0.1
    return np.abs(residuals_exact(s, d, nominal) - r0) > 1e-9 * (1.0 + np.abs(r0))


@pytest.mark.parametrize("asymmetric", [False, True])
def test_sensor_columns_against_residuals_exact(asymmetric):
    nominal = load_calibration().vehicle
    if asymmetric:  # not a symmetric car: the zeros below are not a symmetry
        nominal = dataclasses.replace(nominal, a=1.2, b=1.35, c=0.71, d=0.79)
    rng = np.random.default_rng(3)
    sig = {ch: float(rng.uniform(0.2, 1.0)) for ch in CHANNELS}
    sig.update({f"SpringForce_{c}": float(rng.uniform(3e3, 4e3)) for c in CORNERS})
    der = {k: float(rng.uniform(0.2, 1.0)) for k in DERIVATIVE_KEYS}
    none = np.zeros(len(RESIDUALS), dtype=bool)
    value = np.array([_moved(nominal, sig, der, ch, "value") for ch in SENSORS]).T
    deriv = np.array([_moved(nominal, sig, der, ch, "deriv") if ch in DERIVATIVE_KEYS else none for ch in SENSORS]).T
    for name, code, structural in (("any", value | deriv, EXTENDED_FSM[:, 8:]), ("offset", value, OFFSET_FSM[:, 8:])):
        assert not (code & ~structural).any(), name  # the code never reads what the definitions do not name
        zeros = {(RESIDUALS[j], SENSORS[k]) for j, k in zip(*np.nonzero(structural & ~code), strict=True)}
        assert zeros == set(NUMERICAL_ZEROS), name
    assert set(structure_zeros) == set(NUMERICAL_ZEROS)  # what the isolator's matrices leave out
    # the zero is exact: the left side (Res6) gets no pitch moment, the front axle (Res5) no roll moment
    _, P = corner_force_map(nominal)
    CP = damper_combinations() @ P
    assert (np.abs(CP) > 1e-12).tolist() == [[True, False, True], [True, True, False], [True, True, True]]


def test_component_columns_against_residuals_exact():
    nominal = load_calibration().vehicle
    rng = np.random.default_rng(5)
    sig = {ch: float(rng.uniform(0.2, 1.0)) for ch in CHANNELS}
    der = {k: float(rng.uniform(0.2, 1.0)) for k in DERIVATIVE_KEYS}
    r0 = residuals_exact(sig, der, nominal)
    for k, comp in enumerate(COMPONENTS):
        field, i = ("Ks", k) if k < 4 else ("Bs", k - 4)
        values = list(getattr(nominal, field))
        values[i] *= 1.05
        r = residuals_exact(sig, der, dataclasses.replace(nominal, **{field: tuple(values)}))
        np.testing.assert_array_equal(np.abs(r - r0) > 1e-12, FSM[:, k], err_msg=comp)


# -- the docs' tables are the code's -----------------------------------------------------


def _section() -> str:
    start = DOC.index(SECTION)
    end = DOC.find("\n## ", start + len(SECTION))
    return DOC[start : end if end >= 0 else len(DOC)]


def _table(header: str) -> list[list[str]]:
    lines = _section().splitlines()
    i = next(n for n, line in enumerate(lines) if line.startswith(header))
    out = []
    for line in lines[i + 2 :]:
        if not line.startswith("|"):
            break
        out.append([cell.strip() for cell in line.strip().strip("|").split("|")])
    return out


def matrix_cell(fault: str, j: int) -> str:
    """1: any fault of it shows; d: only through the derivative (a constant offset does not); ·: never."""
    if not EXTENDED_FSM[j, FAULTS.index(fault)]:
        return "·"
    return "1" if OFFSET_FSM[j, FAULTS.index(fault)] else "d"


def test_docs_extended_matrix_is_the_codes():
    table = [[c.strip("`") for c in row] for row in _table("| fault | Res1 |")]
    assert table == [[f, *(matrix_cell(f, j) for j in range(7))] for f in FAULTS]


def equal_column_groups(fsm: np.ndarray) -> list[tuple[tuple[str, ...], tuple[int, ...]]]:
    """Faults with identical columns (not isolable even with exoneration), groups of two or more."""
    groups: dict[tuple[int, ...], list[str]] = {}
    for k, f in enumerate(FAULTS):
        groups.setdefault(tuple(j + 1 for j in np.flatnonzero(fsm[:, k])), []).append(f)
    return [(tuple(fs), col) for col, fs in groups.items() if len(fs) > 1]


def test_docs_equal_columns_table_is_the_codes():
    table = _table("| faults with the same column | residuals |")
    doc = [(tuple(c.strip("` ") for c in row[0].split(",")), row[1]) for row in table]
    code = [(fs, ", ".join(f"Res{j}" for j in col)) for fs, col in equal_column_groups(EXTENDED_FSM)]
    assert doc == code


# -- the peer: Frisk's Fault Diagnosis Toolbox -------------------------------------------

needs_fdt = pytest.mark.skipif(
    importlib.util.find_spec("faultdiagnosistoolbox") is None,
    reason="the Fault Diagnosis Toolbox is not installed: pip install faultdiagnosistoolbox (the test extra)",
)

#: Each measured channel and the model variable it measures.
MEASURES = {
    **{f"SpringForce_{c}": f"Fs_{c}" for c in CORNERS},
    **{f"WheelSpeedZ_{c}": f"mu_{c}" for c in CORNERS},
    "BodyVx": "vx",
    "BodyVy": "vy",
    "BodyVz": "vz",
    "BodyRateX": "wx",
    "BodyRateY": "wy",
    "BodyRateZ": "wz",
    "BodyRoll": "phi",
    "BodyPitch": "theta",
    **{f"MotorTorque_{c}": f"T_{c}" for c in CORNERS},
}


def structural_model(sensor_faults: bool = True):
    """The suspension and body physics of docs/method.md as (name, relation) pairs, toolbox style.

    A relation is the list of the unknowns, knowns and faults it holds, or a differential
    constraint ``DiffConstraint(dx, x)``: dx = d/dt x. Faults are additive, one equation
    each: Ks_i in the spring's rate law, Bs_i in the damper's, a sensor's in its
    measurement equation (without ``sensor_faults`` the sensors are exact). Left out, as
    the residuals leave them out: the unsprung masses and tyres (the measured wheel speeds
    cut them off), the wheel spins, the attitude kinematics (roll and pitch are used only
    for the weight).
    """
    from faultdiagnosistoolbox import DiffConstraint

    eqs: list[tuple[str, object]] = []
    F4, T4 = [f"F_{c}" for c in CORNERS], [f"T_{c}" for c in CORNERS]
    for k, c in enumerate(CORNERS, start=1):
        eqs += [
            (f"spring {c}: dFs = Ks{k} v", [f"dFs_{c}", f"v_{c}", f"Ks{k}"]),
            (f"d/dt Fs_{c}", DiffConstraint(f"dFs_{c}", f"Fs_{c}")),
            (f"damper {c}: Fd = Bs{k} v", [f"Fd_{c}", f"v_{c}", f"Bs{k}"]),
            (f"compression {c}: v = mu - Z", [f"v_{c}", f"mu_{c}", f"Z_{c}"]),
            (f"corner speed {c}: Z = vz + y wx - x wy", [f"Z_{c}", "vz", "wx", "wy"]),
            (f"corner force {c}: F = Fs + Fd", [f"F_{c}", f"Fs_{c}", f"Fd_{c}"]),
        ]
    # Euler's equations with the weight (roll, pitch), drag (vx) and the tyre forces: their sums FxT, FyT
    # (all at one height each, so they enter the roll and pitch moments as sums) and the yaw moment MzT
    eqs += [
        ("Fx: m(vx' + wy vz - wz vy) = FxT - Fa + Wx", ["dvx", "wy", "vz", "wz", "vy", "FxT", "vx", "theta"]),
        ("Fy: m(vy' + wz vx - wx vz) = FyT + Wy", ["dvy", "wz", "vx", "wx", "vz", "FyT", "phi", "theta"]),
        ("Fz: m(vz' + wx vy - wy vx) = sum F + Wz", ["dvz", "wx", "vy", "wy", "vx", *F4, "phi", "theta"]),
        ("Tx: Ixx wx' + (Izz - Iyy) wy wz = sum y F + h FyT", ["dwx", "wy", "wz", *F4, "FyT"]),
        ("Ty: Iyy wy' + (Ixx - Izz) wz wx = -sum x F - (h - R) FxT - sum T", ["dwy", "wz", "wx", *F4, "FxT", *T4]),
        ("Tz: Izz wz' + (Iyy - Ixx) wx wy = MzT", ["dwz", "wx", "wy", "MzT"]),
    ]
    eqs += [(f"d/dt {v}", DiffConstraint(f"d{v}", v)) for v in ("vx", "vy", "vz", "wx", "wy", "wz")]
    eqs += [(f"sensor {ch}", [MEASURES[ch], ch, *([f"f_{ch}"] if sensor_faults else [])]) for ch in CHANNELS]
    return eqs


def toolbox_model(sensor_faults: bool = True):
    import faultdiagnosistoolbox as fdt

    eqs = structural_model(sensor_faults)
    x = [
        *(f"{v}_{c}" for c in CORNERS for v in ("Fs", "dFs", "mu", "Z", "v", "Fd", "F")),
        *("vx", "vy", "vz", "wx", "wy", "wz", "phi", "theta"),
        *("dvx", "dvy", "dvz", "dwx", "dwy", "dwz", "FxT", "FyT", "MzT"),
        *(f"T_{c}" for c in CORNERS),
    ]
    f = [*COMPONENTS, *(f"f_{ch}" for ch in CHANNELS if sensor_faults)]
    modeldef = {"type": "VarStruc", "x": x, "f": f, "z": list(CHANNELS), "rels": [r for _, r in eqs]}
    return fdt.DiagnosisModel(modeldef, name="passive suspension, body DBG")


def toolbox_fault(name: str) -> str:
    return name if name in COMPONENTS else f"f_{name}"


def toolbox_isolability(model, causality: str) -> np.ndarray:
    """``I[i, j]`` in FAULTS order: i isolable from j (the toolbox's im has 1 for *not* isolable)."""
    order = [model.f.index(toolbox_fault(f)) for f in FAULTS]
    im = np.asarray(model.IsolabilityAnalysis(causality=causality))[np.ix_(order, order)]
    iso = im == 0
    np.fill_diagonal(iso, False)
    return iso


@pytest.fixture(scope="module")
def model():
    if importlib.util.find_spec("faultdiagnosistoolbox") is None:
        pytest.skip("the Fault Diagnosis Toolbox is not installed: pip install faultdiagnosistoolbox (the test extra)")
    return toolbox_model()


#: Where the toolbox isolates fault i from fault j and our seven residuals do not (no exoneration on either
#: side). Rows: (the faults j, the faults i, the reason). The structural redundancy is 7 and our seven residuals
#: are independent, so every test the toolbox finds is a combination of ours (with derivatives): the structure
#: allows it; the ECU does not form it.
TOOLBOX_DIFFERENCES: tuple[tuple[tuple[str, ...], tuple[str, ...], str], ...] = (
    (
        CORNER_SPEED,
        FAULTS,
        "vz, wx, wy are in every residual (the corner speeds Z_i). Four spring relations give four corner speeds "
        "for three unknowns, so combinations without one of them exist (Res1 - Res2 holds neither vz nor wy)",
    ),
    *(
        (
            (f"SpringForce_{c}", f"WheelSpeedZ_{c}"),
            (f"Ks{k}", f"Bs{k}", f"SpringForce_{c}", f"WheelSpeedZ_{c}"),
            f"every residual with Ks{k} or Bs{k} reads both sensors of corner {c}; the structure computes the spring "
            f"force from the body equations and the damper (Ks{k} Res{k} and the derivative of a damper residual "
            f"combine to a test without SpringForce_{c}) or the wheel speed from the spring relation",
        )
        for k, c in enumerate(CORNERS, start=1)
    ),
    (
        ("Bs1", "SpringForce_FL", "WheelSpeedZ_FL"),
        ("Bs2", "Bs3", "Bs4", *BODY_ONLY),
        "corner FL (ResA) is in all three damper residuals; of the six warp-free pair tests the three without it, "
        "ResB - ResC = Res5 - Res6, ResB + ResD = Res5 + Res7, ResC + ResD = Res6 + Res7, are not formed",
    ),
    (
        BODY_ONLY,
        ("Bs1", "Bs2", "Bs3", "Bs4", *BODY_ONLY),
        "every damper residual uses all three body equations (pinv(M)) and so every body channel; tests on fewer "
        "body equations leave channels out (the vertical equation holds no motor torque and no yaw rate). The "
        "motor torques enter only as their sum in the pitch equation: no test separates them, and ours neither",
    ),
)


def _reasons(i: str, j: str) -> list[int]:
    return [n for n, (js, is_, _) in enumerate(TOOLBOX_DIFFERENCES) if j in js and i in is_]


def _print_matrix(title: str, m: np.ndarray, rows_: tuple[str, ...], cols: tuple[str, ...]) -> None:
    abbrev = (("SpringForce_", "F"), ("WheelSpeedZ_", "W"), ("MotorTorque_", "T"), ("Body", ""), ("Rate", "w"))
    short = list(cols)
    for long, brief in abbrev:
        short = [c.replace(long, brief) for c in short]
    print(f"\n{title}")
    print(" " * 15 + "".join(f"{c:>4}" for c in short))
    for name, row in zip(rows_, m, strict=True):
        print(f"{name:>15}" + "".join(f"{'1' if v else '·':>4}" for v in row))


@needs_fdt
def test_toolbox_redundancy_equals_the_number_of_residuals(model):
    assert model.Redundancy() == len(RESIDUALS)
    assert (model.ne(), model.nx(), model.nf(), model.nz()) == (56, 49, 28, 20)


@needs_fdt
@pytest.mark.parametrize("causality", ["der", "mixed"])
def test_toolbox_detectability_equals_ours(model, causality):
    df, ndf = model.DetectabilityAnalysis(causality=causality)
    assert ndf == []
    assert sorted(df) == sorted(toolbox_fault(f) for f, d in zip(FAULTS, detectable(EXTENDED_FSM), strict=True) if d)


@needs_fdt
def test_toolbox_isolability_against_ours(model):
    """Our residuals are in derivative causality; the toolbox's derivative and mixed analyses agree here."""
    peer = toolbox_isolability(model, "der")
    np.testing.assert_array_equal(peer, toolbox_isolability(model, "mixed"))
    ours = isolability(EXTENDED_FSM)
    _print_matrix("Extended fault signature matrix (ours, derived from ResidualDef)", EXTENDED_FSM, RESIDUALS, FAULTS)
    _print_matrix("Isolability, ours (row isolable from column, no exoneration)", ours, FAULTS, FAULTS)
    _print_matrix("Isolability, faultdiagnosistoolbox (derivative causality)", peer, FAULTS, FAULTS)
    # nothing we isolate is structurally impossible, not even with exoneration
    assert not (ours & ~peer).any()
    assert not (isolability(EXTENDED_FSM, exoneration=True) & ~peer).any()
    # every pair the toolbox isolates and we do not has exactly one documented reason
    diff = [(FAULTS[i], FAULTS[j]) for i, j in zip(*np.nonzero(peer & ~ours), strict=True)]
    print(f"\n{len(diff)} pairs the structure isolates and our residuals do not")
    unexplained = [(i, j) for i, j in diff if len(_reasons(i, j)) != 1]
    assert unexplained == []
    used = {_reasons(i, j)[0] for i, j in diff}
    assert used == set(range(len(TOOLBOX_DIFFERENCES)))  # no row documents a difference that is not there
    counts = [sum(_reasons(i, j) == [n] for i, j in diff) for n in range(len(TOOLBOX_DIFFERENCES))]
    for n, (_, _, why) in enumerate(TOOLBOX_DIFFERENCES):
        print(f"  {counts[n]:3d} pairs: {why}")
    assert counts == [81, 6, 6, 6, 6, 36, 96] and len(diff) == 237  # the numbers docs/method.md gives
    # the components alone: the toolbox isolates all eight; ours (FSM) all eight with exoneration,
    # and without it Bs2..Bs4 from Bs1 are the warp row
    assert peer[:8, :8].sum() == 8 * 7
    assert [(i, j) for i, j in diff if i in COMPONENTS and j in COMPONENTS] == [
        ("Bs2", "Bs1"),
        ("Bs3", "Bs1"),
        ("Bs4", "Bs1"),
    ]


@needs_fdt
def test_toolbox_test_sets_of_the_components():
    """The toolbox's own signature matrix: its minimal test sets (MTES) for the component faults.

    Four spring tests and the six warp-free damper pairs; our seven residuals are seven of
    these ten, and the three pairs without Bs1 are the ones we do not form.
    """
    peer = toolbox_model(sensor_faults=False)
    assert peer.f == list(COMPONENTS)
    fsm = np.asarray(peer.FSM(peer.MTES()), dtype=bool)
    _print_matrix(
        "Fault signature matrix of the toolbox's minimal test sets (MTES)",
        fsm,
        tuple(f"test {n + 1}" for n in range(len(fsm))),
        COMPONENTS,
    )
    tests = sorted(tuple(c for c, b in zip(COMPONENTS, row, strict=True) if b) for row in fsm)
    springs = [(f"Ks{k}",) for k in range(1, 5)]
    pairs = [(f"Bs{i}", f"Bs{j}") for i in range(1, 5) for j in range(i + 1, 5)]
    assert tests == sorted(springs + pairs)
    ours = [tuple(c for c, b in zip(COMPONENTS, FSM[j], strict=True) if b) for j in range(len(RESIDUALS))]
    assert set(ours) <= set(tests)
    assert sorted(set(tests) - set(ours)) == [("Bs2", "Bs3"), ("Bs2", "Bs4"), ("Bs3", "Bs4")]
    # on the ten, every component is isolable from every other, no exoneration needed
    im = np.asarray(peer.IsolabilityAnalysisFSM(fsm.astype(np.int64)))
    np.testing.assert_array_equal(im, np.eye(8, dtype=np.int64))


@needs_fdt
def test_toolbox_integral_causality_loses_the_dampers(model):
    """The paper's remark: in integral causality the dampers are not isolable from one another.

    Without differentiation the tyre-force sums (which need vx', vy') are unknown, so the
    roll and pitch equations are lost; the vertical equation alone holds all four dampers.
    """
    iso = toolbox_isolability(model, "int")
    bs = [FAULTS.index(f"Bs{k}") for k in range(1, 5)]
    assert not iso[np.ix_(bs, bs)].any()
    df, ndf = model.DetectabilityAnalysis(causality="int")
    assert sorted(ndf) == sorted(["f_BodyRateZ", *(f"f_MotorTorque_{c}" for c in CORNERS)])
