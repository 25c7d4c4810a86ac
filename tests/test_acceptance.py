"""Acceptance of the whole system (docs/calibration.md#acceptance-limits), judged from the bus like a bench.

Every run goes plant -> virtual CAN bus -> ECU -> virtual CAN bus -> bench
(``plant_sim.bench.inprocess.run_virtual``); the verdict comes from the FDI_DTC frames only.
Figures of the paper (docs/method.md#the-papers-experiments) with noise "none" and with the default sensor
noise over five seeds; the healthy run; every single fault; a double damper fault.

Reproduce one case by hand with, e.g.::

    fdi-hil scenarios/paper_fig17.toml --seed 3 --plot fig17.png
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from ecu_fdi.core.calibration import load_calibration
from plant_sim.bench.checks import checks
from plant_sim.bench.inprocess import run_virtual
from plant_sim.scenario import FaultSpec, load_scenario

ROOT = Path(__file__).resolve().parent.parent
SCEN = ROOT / "scenarios"
SEEDS = (1, 2, 3, 4, 5)

# (latency after onset, clear after the window, |estimate error|) per noise mode
LIMITS = {"none": (0.3, 1.5, 0.02), "default": (1.0, 1.5, 0.03)}


def injected_of(scenario):
    return [
        {"component": f.component, "change": f.change, "start_s": f.start_s, "end_s": f.end_s} for f in scenario.faults
    ]


def run(scenario, noise, seed=None):
    res = run_virtual(scenario, noise=noise, seed=seed)
    return res, res.dtcs.detections(), res.dtcs.other_dtcs()


#: Bs1 shares its column with five body channels (docs/method.md#bs1-against-the-body-channels): it is
#: named alone once the body test favours it over their faults; while the test weighs, the verdict
#: is undecided for at most the isolation's timeout, then the not-isolable DTC with Bs1 the only
#: component candidate and those channels' implausible DTCs
BS1_SENSOR_DTCS = {"C1B20-64", "C1B21-64", "C1B25-64", "C1B26-64", "C1B27-64"}
BS1_ALSO = {f"C1B3{i}-64" for i in range(4)}  # the motor torques, while Res6 lags
ISOLATION_TIMEOUT_S = load_calibration().evaluation.isolation_timeout_s


def _split_bs1(scenario, det, other, lat, clear, est):
    """The Bs1 windows, judged here: a C1A30-92 {Bs1} (with the body channels' DTCs) may come
    before Bs1 is named alone. The first decision naming Bs1 (alone or as the only candidate)
    must come within ``lat`` of the onset, Bs1 alone (C1A20-92) within ``lat`` + the isolation's
    timeout, with its estimate within ``est`` and healed within ``clear`` of the fault's end.
    What is left goes to ``checks`` as before."""
    injected = []
    for f in injected_of(scenario):
        if f["component"] != "Bs1":
            injected.append(f)
            continue

        def during(d, f=f):
            return f["start_s"] - 0.05 <= d["detected_s"] <= f["end_s"] + clear

        shared = [d for d in det if during(d) and d["dtc"] == "C1A30-92" and d["candidates"] == ["Bs1"]]
        alone = [d for d in det if during(d) and d["component"] == "Bs1" and d["dtc"] != "C1A30-92"]
        assert alone, (f, det)
        first = min(d["detected_s"] for d in shared + alone)
        assert first - f["start_s"] <= lat, (f, shared, alone)
        a = alone[0]
        assert a["detected_s"] - f["start_s"] <= lat + ISOLATION_TIMEOUT_S, (f, alone)
        assert a["cleared_s"] is not None and a["cleared_s"] - f["end_s"] <= clear, (f, alone)
        assert abs(a["estimated_change"] - f["change"]) <= est, (f, alone)
        if shared:
            sensors = {o["dtc"] for o in other if during(o)}
            assert sensors <= BS1_SENSOR_DTCS | BS1_ALSO, (f, other)
            other = [o for o in other if not during(o)]
        det = [d for d in det if d not in shared and d is not a]
    return injected, det, other


def assert_meets(scenario, noise, seed=None):
    res, det, other = run(scenario, noise, seed)
    lat, clear, est = LIMITS[noise]
    injected, det, other = _split_bs1(scenario, det, other, lat, clear, est)
    verdict = checks(injected, det, other, lat, clear, est)
    failed = [c for c in verdict if not c["ok"]]
    assert not failed, f"{scenario.name} noise={noise} seed={seed}: {failed}\ndetections: {det}\nother: {other}"
    return res


@pytest.mark.parametrize("name", ["paper_fig16", "paper_fig17"])
def test_paper_experiment_noise_free(name):
    assert_meets(load_scenario(SCEN / f"{name}.toml"), "none")


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("name", ["paper_fig16", "paper_fig17"])
def test_paper_experiment_with_sensor_noise(name, seed):
    assert_meets(load_scenario(SCEN / f"{name}.toml"), "default", seed)


@pytest.mark.slow
@pytest.mark.parametrize("noise, seed", [("none", None)] + [("default", s) for s in SEEDS])
def test_no_false_alarm_when_healthy(noise, seed):
    res, det, other = run(load_scenario(SCEN / "nominal.toml"), noise, seed)
    assert det == [] and other == [], f"nominal noise={noise} seed={seed}: {det} {other}"
    assert res.frames["rejected"] == {"crc": 0, "counter": 0, "timeout": 0, "range": 0, "gradient": 0, "dlc": 0}


@pytest.mark.parametrize("component", ["Ks1", "Ks2", "Ks3", "Ks4", "Bs1", "Bs2", "Bs3", "Bs4"])
def test_every_single_fault_is_isolated(component):
    """A 5 % change of each component, with the default noise: confirmed for that component
    (never another one, never a candidate set) while the fault is there, healed after it.

    Bs1 too, though five body-motion channels have its column: the body test tells its change
    from their faults (docs/method.md#bs1-against-the-body-channels)."""
    scenario = load_scenario(SCEN / "single" / f"{component.lower()}.toml")
    (fault,) = scenario.faults
    assert fault.component == component and abs(fault.change) == 0.05
    _res, det, other = run(scenario, "default")
    assert det, det
    assert other == [], (det, other)
    assert all(d["component"] == component and d["candidates"] == [component] for d in det), det
    assert fault.start_s < det[0]["detected_s"] < fault.end_s, det
    assert all(d["cleared_s"] is not None and d["cleared_s"] <= fault.end_s + 1.5 for d in det), det
    longest = max(det, key=lambda d: d["cleared_s"] - d["detected_s"])
    assert abs(longest["estimated_change"] - fault.change) <= 0.03, det


def test_double_damper_fault_reports_a_candidate_set():
    base = load_scenario(SCEN / "single" / "bs1.toml")
    f = base.faults[0]
    scenario = dataclasses.replace(base, name="double-bs1-bs2", faults=(f, FaultSpec("Bs2", +0.10, f.start_s, f.end_s)))
    _res, det, _other = run(scenario, "default")
    during = [d for d in det if f.start_s <= d["detected_s"] <= f.end_s]
    assert during, f"no detection of the double fault: {det}"
    # Never a single guessed component: an ambiguous detection with both in the candidates.
    assert all(d["component"] is None for d in during), during
    assert any({"Bs1", "Bs2"} <= set(d["candidates"]) for d in during), during
