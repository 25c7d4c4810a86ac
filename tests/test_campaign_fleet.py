"""Fleet campaigns (plant_sim/bench/campaign/fleet*.py): cars with production tolerance, each
learned once, their trips diagnosed with the learned calibration; draws, payloads, the two
phases and the report. Seeded throughout; no wall-clock assertions."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from ecu_fdi.contract.errors import ConfigError
from plant_sim.bench.campaign import fleet_run
from plant_sim.bench.campaign.cli import main
from plant_sim.bench.campaign.execute import run_fleet
from plant_sim.bench.campaign.fleet import (
    PLANT,
    FleetSpec,
    composed_vehicle,
    draw_car,
    draw_trip,
    fleet_from_table,
    load_any_spec,
    payload_truth,
)
from plant_sim.bench.campaign.fleet_summary import summarise_fleet
from plant_sim.bench.campaign.spec import CampaignSpec

ROOT = Path(__file__).resolve().parent.parent
COMPS = ("Ks1", "Ks2", "Ks3", "Ks4", "Bs1", "Bs2", "Bs3", "Bs4")

TINY_TOML = """\
name = "tiny-fleet"
seed = 11
[fleet]
cars = 2
trips_per_car = 2
healthy_fraction = 0.25
[learn]
method = "{method}"
duration_s = {learn_s}
[trip]
duration_s = [30.0, 40.0]
road_classes = ["A", "C"]
[fault]
onset_s = [8.0, 12.0]
min_duration_s = 15.0
"""


def tiny(method: str = "truth", learn_s: float = 20.0, **over) -> FleetSpec:
    table = {
        "name": "tiny-fleet",
        "seed": 11,
        "fleet": {"cars": 2, "trips_per_car": 2, "healthy_fraction": 0.25},
        "learn": {"method": method, "duration_s": learn_s},
        "trip": {"duration_s": [30.0, 40.0], "road_classes": ["A", "C"]},
        "fault": {"onset_s": [8.0, 12.0], "min_duration_s": 15.0},
    }
    for k, v in over.items():
        table[k] = {**table.get(k, {}), **v} if isinstance(v, dict) else v
    return fleet_from_table(table, "tiny")


# ---- specs ------------------------------------------------------------------------------------


def test_shipped_fleet_specs_load_and_the_others_stay_campaigns():
    full = load_any_spec(ROOT / "campaigns" / "fleet.toml")
    smoke = load_any_spec(ROOT / "campaigns" / "fleet-smoke.toml")
    assert isinstance(full, FleetSpec) and isinstance(smoke, FleetSpec)
    assert full.n_runs == full.fleet.cars * full.fleet.trips_per_car == 400
    assert smoke.n_runs == 12 and smoke.fleet.cars == 4
    assert full.learn.duration_s == smoke.learn.duration_s == 600.0 and full.learn.method == "ecu"
    for name in ("smoke", "full", "ideal"):
        assert isinstance(load_any_spec(ROOT / "campaigns" / f"{name}.toml"), CampaignSpec)
    layout = full.layout()
    healthy = sum(c is None for c in layout)
    assert healthy == 160
    counts = {c: layout.count(c) for c in COMPS}
    assert max(counts.values()) - min(counts.values()) <= 1  # every component its share


@pytest.mark.parametrize(
    ("over", "message"),
    [
        ({"fleet": {"carz": 3}}, "carz"),
        ({"tolerance": {"Ks": 0.5}}, "tolerance.Ks"),
        ({"learn": {"method": "oracle"}}, "learn.method"),
        ({"trip": {"road_classes": ["Z"]}}, "trip.road_classes"),
        ({"trip": {"manoeuvres": ["drift"]}}, "trip.manoeuvres"),
        ({"payload": {"places": ["roof"]}}, "payload.places"),
        ({"fault": {"onset_s": [25.0, 30.0]}}, "fault.onset_s"),
    ],
)
def test_bad_fleet_specs_name_the_key(over, message):
    with pytest.raises(ConfigError, match=message):
        tiny(**over)


# ---- draws ------------------------------------------------------------------------------------


def test_draws_are_deterministic_per_seed_car_and_trip():
    spec = tiny()
    a, b = draw_car(spec, 1), draw_car(spec, 1)
    assert json.dumps(a.params, sort_keys=True) == json.dumps(b.params, sort_keys=True)
    assert a.vehicle == b.vehicle and a.scenario == b.scenario
    assert draw_car(spec, 0).factors != a.factors
    t1, t2 = draw_trip(spec, 3), draw_trip(spec, 3)
    assert json.dumps(t1.params, sort_keys=True) == json.dumps(t2.params, sort_keys=True)
    assert t1.scenario == t2.scenario and t1.seed == t2.seed
    # a car and a trip depend on (seed, car, trip) only: a bigger fleet draws them the same
    big = tiny(fleet={"cars": 5, "trips_per_car": 2})
    assert draw_car(big, 1).factors == a.factors
    u1 = draw_trip(big, 3).params
    for key in ("payload", "road", "drive", "duration_s", "noise_seed"):
        assert u1[key] == t1.params[key]
    # another seed, another fleet
    other = tiny(seed=12)
    assert draw_car(other, 1).factors != a.factors


def test_production_tolerance_draws_stay_within_their_bounds():
    spec = tiny(fleet={"cars": 200, "trips_per_car": 1})
    tol = {"Ks": 0.05, "Bs": 0.10, "mu": 0.05, "Kt": 0.10}
    nominal = spec.vehicle_params
    seen = {k: [] for k in tol}
    for car in range(200):
        c = draw_car(spec, car)
        for name, f in c.factors.items():
            kind = name[:2]
            assert 1.0 - tol[kind] <= f <= 1.0 + tol[kind], (car, name, f)
            seen[kind].append(f)
        for i in range(4):
            assert c.vehicle.Ks[i] == pytest.approx(nominal.Ks[i] * c.factors[f"Ks{i + 1}"])
            assert c.vehicle.Bs[i] == pytest.approx(nominal.Bs[i] * c.factors[f"Bs{i + 1}"])
            if c.params["tolerance_applied"]["Kt"]:
                assert c.vehicle.Kt[i] == pytest.approx(nominal.Kt[i] * c.factors[f"Kt{i + 1}"])
                assert c.vehicle.mu[i] == pytest.approx(nominal.mu[i] * c.factors[f"mu{i + 1}"])
    for kind, values in seen.items():  # uniform over the whole band
        assert min(values) < 1.0 - 0.9 * tol[kind] and max(values) > 1.0 + 0.9 * tol[kind]
        assert abs(np.mean(values) - 1.0) < 0.1 * tol[kind]


def test_trip_draws_cover_their_ranges_and_faults_are_relative_to_the_car_as_built():
    spec = tiny(fleet={"cars": 10, "trips_per_car": 6, "healthy_fraction": 0.2})
    for i in range(spec.n_runs):
        t = draw_trip(spec, i)
        p = t.params
        assert 30.0 <= p["duration_s"] <= 40.0 and p["road"]["class"] in ("A", "C")
        total = sum(x["mass_kg"] for x in p["payload"])
        assert 0.0 <= total <= 400.0 and p["load_truth"]["payload_kg"] == pytest.approx(total)
        for x in p["payload"]:
            box = (spec.payload.cabin_x_m, spec.payload.cabin_y_m) if x["place"] == "cabin" else None
            box = box or (spec.payload.boot_x_m, spec.payload.boot_y_m)
            assert box[0][0] <= x["x_m"] <= box[0][1] and box[1][0] <= x["y_m"] <= box[1][1]
        if p["component"] is None:
            assert t.scenario.faults == ()
            continue
        size = abs(p["change"])
        lo, hi = spec.fault.spring_size if p["component"].startswith("Ks") else spec.fault.damper_size
        assert lo <= size <= hi
        (f,) = t.scenario.faults
        assert f.component == p["component"] and f.change == p["change"] and f.end_s == p["duration_s"]
        assert p["duration_s"] - f.start_s >= spec.fault.min_duration_s - 1e-9
        # the plant's part is the car's built value, the change relative to it
        car = draw_car(spec, p["car"])
        j = COMPS.index(p["component"])
        assert (*t.vehicle.Ks, *t.vehicle.Bs)[j] == (*car.vehicle.Ks, *car.vehicle.Bs)[j]


def test_payload_composition_is_consistent():
    spec = tiny()
    v = spec.vehicle_params
    items = [
        {"mass_kg": 80.0, "x_m": 0.2, "y_m": 0.35, "z_m": -0.2, "Ixx": 2.0, "Iyy": 3.0, "Izz": 1.5},
        {"mass_kg": 120.0, "x_m": -1.8, "y_m": -0.1, "z_m": -0.1, "Ixx": 12.0, "Iyy": 5.0, "Izz": 13.0},
    ]
    t = payload_truth(v, items)
    M = v.m + 200.0
    x = (80.0 * 0.2 - 120.0 * 1.8) / M
    y = (80.0 * 0.35 - 120.0 * 0.1) / M
    z = (-80.0 * 0.2 - 120.0 * 0.1) / M
    assert t["m"] == pytest.approx(M) and t["x_cg"] == pytest.approx(x) and t["y_cg"] == pytest.approx(y)
    iyy = v.Iyy + v.m * (x**2 + z**2) + 3.0 + 80.0 * ((0.2 - x) ** 2 + (-0.2 - z) ** 2)
    iyy += 5.0 + 120.0 * ((-1.8 - x) ** 2 + (-0.1 - z) ** 2)
    assert t["Iyy"] == pytest.approx(iyy)
    # the loaded car the plant drives: the body frame at the new CoM, the same mass and inertias
    built = draw_car(spec, 0).vehicle
    if PLANT["payload"]:
        from plant_sim.params import Payload, with_payload

        loaded = with_payload(
            built,
            [
                Payload(**{k: p[k] for k in ("mass_kg", "x_m", "y_m", "z_m")}, Ixx=p["Ixx"], Iyy=p["Iyy"], Izz=p["Izz"])
                for p in items
            ],
        )
    else:
        loaded = composed_vehicle(built, items)
    tb = payload_truth(built, items)
    assert loaded.m == pytest.approx(tb["m"])
    assert loaded.a == pytest.approx(built.a - tb["x_cg"]) and loaded.b == pytest.approx(built.b + tb["x_cg"])
    assert loaded.c == pytest.approx(built.c - tb["y_cg"]) and loaded.d == pytest.approx(built.d + tb["y_cg"])
    for k in ("Ixx", "Iyy", "Izz"):
        assert getattr(loaded, k) == pytest.approx(tb[k], rel=1e-9)


def test_a_trips_plant_carries_its_payload():
    spec = tiny()
    for i in range(spec.n_runs):
        t = draw_trip(spec, i)
        session = fleet_run.make_plant(t, None)
        truth = t.params["load_truth"]
        assert session.vehicle.m == pytest.approx(truth["m"])
        assert session.vehicle.a == pytest.approx(draw_car(spec, t.car).vehicle.a - truth["x_cg"])
        assert session.vehicle.Ixx == pytest.approx(truth["Ixx"], rel=1e-9)


# ---- the two phases ---------------------------------------------------------------------------


def _counting_learn(monkeypatch, log: Path):
    real = fleet_run.learn_car

    def counted(spec, car):
        with open(log, "a", encoding="utf-8") as fh:  # the forked workers append here too
            fh.write(f"{car}\n")
        return real(spec, car)

    monkeypatch.setattr(fleet_run, "learn_car", counted)


def test_learning_runs_once_per_car_and_its_calibration_reaches_the_trips(tmp_path, monkeypatch):
    spec = tiny(fleet={"cars": 2, "trips_per_car": 3})
    log = tmp_path / "learned.txt"
    _counting_learn(monkeypatch, log)
    cals: dict = {}
    cars, trips = run_fleet(spec, workers=2, calibrations=cals)
    assert sorted(log.read_text().split()) == ["0", "1"]  # once per car, not once per trip
    assert [c["car"] for c in cars] == [0, 1] and all(c["status"] == "ok" for c in cars)
    assert [r["index"] for r in trips] == list(range(6)) and all(r["status"] == "ok" for r in trips)
    for r in trips:
        car = draw_car(spec, r["car"])
        assert cals[r["car"]].vehicle.Ks == car.vehicle.Ks  # method truth: the car's own springs
        assert all(abs(d) < 1e-12 for d in r["params"]["deviation_vs_calibration"].values())
    # a rerun of one trip learns its car only
    log.unlink()
    _, again = run_fleet(spec, indices=[4], workers=1)
    assert log.read_text().split() == ["1"]
    assert json.dumps(again[0], sort_keys=True) == json.dumps(trips[4], sort_keys=True)


def test_a_car_that_does_not_learn_has_its_trips_reported_not_diagnosed(monkeypatch):
    spec = tiny()

    def fails(spec, car):
        record, cal = real(spec, car)
        if car == 1:
            record.update(status="not_learned", error="learning did not adopt a baseline: INSUFFICIENT")
            cal = None
        return record, cal

    real = fleet_run.learn_car
    monkeypatch.setattr(fleet_run, "learn_car", fails)
    cars, trips = run_fleet(spec, workers=1)
    assert [c["status"] for c in cars] == ["ok", "not_learned"]
    assert [r["status"] for r in trips] == ["ok", "ok", "error", "error"]
    assert "no learned calibration" in trips[2]["error"]
    s = summarise_fleet(spec, cars, trips)
    assert s["learning"]["not_learned"] == 1 and s["failed_cars"][0]["car"] == 1
    assert {t["key"]: t["met"] for t in s["targets"]}["baseline"] is False
    assert len(s["body"]["failed"]) == 2


# ---- the report -------------------------------------------------------------------------------


def _record(index, comp, change, road, outcome, duration=120.0, onset=30.0):
    if outcome.get("estimated_change") is not None:
        outcome = {**outcome, "est_error": outcome["estimated_change"] - change}
    return {
        "index": index,
        "car": 0,
        "trip": index,
        "status": "ok",
        "params": {
            "component": comp,
            "change": change,
            "change_vs_calibration": change,
            "onset_s": onset if comp else None,
            "end_s": duration if comp else None,
            "duration_s": duration,
            "road": {"kind": "iso8608", "class": road},
            "steering": {"kind": "cruise"},
            "drive": {"events": [{"kind": "stop"}]},
        },
        "outcome": {
            "detected": False,
            "delay_s": None,
            "isolated": False,
            "isolation_delay_s": None,
            "reported": None,
            "estimated_change": None,
            "est_error": None,
            "exposure_s": onset if comp else duration,
            "false_alarms": [],
            "detections": [],
            "other_dtcs": [],
            "load": {
                "truth": {"payload_kg": 100.0},
                "mass_error_pct": 0.2,
                "cog_x_error_cm": -0.5,
                "cog_y_error_cm": 0.3,
            },
            **outcome,
        },
    }


def _iso(delay, est):
    return {"detected": True, "delay_s": delay, "isolated": True, "isolation_delay_s": delay, "estimated_change": est}


def test_targets_road_a_apart_and_size_bins():
    spec = tiny()
    cars = [
        {
            "car": 0,
            "status": "ok",
            "learn": {"method": "ecu", "message": "DONE"},
            "learned_error": {**{c: 0.003 for c in COMPS[:4]}, **{c: 0.01 for c in COMPS[4:]}},
        }
    ]
    recs = [
        _record(0, "Ks1", -0.10, "C", _iso(0.4, -0.102)),
        _record(1, "Ks2", -0.06, "B", _iso(0.8, -0.058)),
        _record(2, "Ks3", 0.04, "D", _iso(2.0, 0.043)),
        # road A: a miss is allowed, another component named alone is a wrong verdict
        _record(3, "Ks4", -0.05, "A", {}),
        _record(
            4,
            "Bs1",
            -0.30,
            "A",
            {
                "detected": True,
                "delay_s": 1.0,
                "reported": "Bs2",
                "detections": [{"t": 31.0, "component": "Bs2", "candidates": ["Bs2"]}],
            },
        ),
        _record(
            5,
            None,
            None,
            "A",
            {"false_alarms": [{"t": 3.0, "dtc": "C1A30-92", "component": None, "candidates": ["Ks1", "Ks2"]}]},
        ),
        _record(6, None, None, "C", {}),
    ]
    s = summarise_fleet(spec, cars, recs)
    a = s["road_a"]
    assert a["faulty"] == 2 and a["verdicts"] == {"correct": 0, "no_verdict": 1, "imprecise": 0, "wrong": 1}
    assert a["wrong_verdicts"] == 2 and a["wrong_trips"] == [4, 5]
    assert s["body"]["runs"]["ok"] == 4  # road A stays out of the B-D figures
    t = {row["key"]: row for row in s["targets"]}
    assert t["springs_5"]["met"] is True  # the two springs >= 5 % (road B, C) isolated within 0.8 s
    assert t["springs_5"]["rate"]["k"] == 2 and t["springs_5"]["rate"]["n"] == 2
    assert t["springs_5"]["isolation_delay_s"]["p95"] == pytest.approx(0.78)
    assert t["springs_3"]["met"] is True and t["springs_3"]["rate"]["n"] == 3
    assert t["false_alarms"]["met"] is False  # one alarm (road A) and far less than 10 h
    assert t["baseline"]["met"] is True and t["load"]["met"] is True
    assert t["spring_estimate"]["met"] is True  # |errors| 0.2, 0.2, 0.3 pp
    bins = s["size_bins"]["spring"]
    assert [b["isolation"]["n"] for b in bins] == [1, 1, 1, 0]
    assert s["by_manoeuvre"][0]["group"] == "stop"


def test_springs_5_needs_the_delay_too():
    spec = tiny()
    recs = [_record(i, "Ks1", -0.08, "B", _iso(0.5 if i else 3.0, -0.08)) for i in range(10)]
    s = summarise_fleet(spec, [], recs)
    t = {row["key"]: row for row in s["targets"]}
    assert t["springs_5"]["rate"]["rate"] == 1.0 and t["springs_5"]["isolation_delay_s"]["p95"] > 1.0
    assert t["springs_5"]["met"] is False


def _write_tiny(tmp_path: Path, method: str = "truth", learn_s: float = 20.0) -> Path:
    path = tmp_path / "tiny-fleet.toml"
    path.write_text(TINY_TOML.format(method=method, learn_s=learn_s), encoding="utf-8")
    return path


def test_a_tiny_fleet_runs_end_to_end_through_the_cli(tmp_path):
    spec_path = _write_tiny(tmp_path)
    out = tmp_path / "out"
    assert main([str(spec_path), "--out", str(out), "-q", "--workers", "2"]) == 0
    cars = [json.loads(line) for line in (out / "cars.jsonl").read_text().splitlines()]
    runs = [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines()]
    assert [c["car"] for c in cars] == [0, 1] and [r["index"] for r in runs] == [0, 1, 2, 3]
    assert all("load" in r["outcome"] for r in runs)
    s = json.loads((out / "summary.json").read_text())
    assert {"targets", "learning", "load", "road_a", "size_bins", "body"} <= set(s)
    assert [t["key"] for t in s["targets"]] == [
        "false_alarms",
        "springs_5",
        "springs_3",
        "spring_estimate",
        "baseline",
        "load",
    ]
    md = (out / "summary.md").read_text()
    for heading in (
        "## Targets",
        "## Learned baseline per car",
        "## Load estimate per trip",
        "## Road class A (reported apart)",
        "## Isolation by size, roads B-D",
        "## Detection and isolation per component",
        "## False alarms in healthy driving",
    ):
        assert heading in md
    assert "| false alarms, healthy driving | 0 in >= 10 h" in md
    # a trip's rerun command reruns that trip (its car learned again) to the same record
    rerun = runs[3]["rerun"]
    assert rerun.endswith("--only 3 --out rerun-3")
    out2 = tmp_path / "rerun"
    assert main([str(spec_path), "--only", "3", "--out", str(out2), "-q"]) == 0
    (again,) = [json.loads(line) for line in (out2 / "runs.jsonl").read_text().splitlines()]
    assert json.dumps(again, sort_keys=True) == json.dumps(runs[3], sort_keys=True)
    assert [json.loads(x)["car"] for x in (out2 / "cars.jsonl").read_text().splitlines()] == [1]


def test_learning_with_the_ecu_when_it_has_it(tmp_path):
    """The real phase 1 (ecu_fdi.shell.learn) on one short drive: the car's record says what the
    learning said, learned values and errors when it adopted a baseline."""
    pytest.importorskip("ecu_fdi.shell.learn", reason="the ECU's baseline learning has not landed")
    spec = tiny(method="ecu", learn_s=90.0, fleet={"cars": 1, "trips_per_car": 1})
    record, cal = fleet_run.learn_car(spec, 0)
    assert record["status"] in ("ok", "not_learned"), record.get("traceback")
    assert record["learn"]["method"] == "ecu" and isinstance(record["learn"]["ok"], bool)
    if record["status"] == "ok":
        assert cal is not None and set(record["learned_error"]) == set(COMPS)
        assert all(math.isfinite(v) and abs(v) < 0.3 for v in record["learned_error"].values())


def test_a_tiny_fleet_on_a_dask_cluster_gives_the_local_results(tmp_path):
    """Both phases as Dask tasks (the learned calibrations travel with the trips): the same
    cars.jsonl, runs.jsonl and summary.json as the local pool."""
    import logging

    distributed = pytest.importorskip("distributed", reason="Dask's distributed is an optional extra")
    spec_path = _write_tiny(tmp_path)
    with distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
        silence_logs=logging.ERROR,
    ) as cluster:
        code = main([str(spec_path), "--out", str(tmp_path / "dask"), "--scheduler", cluster.scheduler_address, "-q"])
        assert code == 0
    assert main([str(spec_path), "--out", str(tmp_path / "local"), "--workers", "2", "-q"]) == 0
    for name in ("cars.jsonl", "runs.jsonl", "summary.json"):
        assert (tmp_path / "dask" / name).read_bytes() == (tmp_path / "local" / name).read_bytes(), name


def test_a_plotted_trip_rerun(tmp_path):
    pytest.importorskip("matplotlib", reason="the plot extra: pip install '.[plot]'")
    spec_path = _write_tiny(tmp_path)
    out = tmp_path / "plot"
    assert main([str(spec_path), "--only", "1", "--plot-runs", "--out", str(out), "-q"]) == 0
    assert (out / "run-1.png").stat().st_size > 10_000


def test_a_fault_persists_into_follow_up_drives_with_the_ecus_memory_carried():
    """[fault] persist_s: a damper trip's fault stays in the car's next drives (their own seeds),
    the ECU's DTC memory and sequential evidence carried, until confirmed or persist_s of driving."""
    spec = tiny(
        fleet={"cars": 1, "trips_per_car": 1, "healthy_fraction": 0.0, "components": ["Bs3"]},
        trip={"duration_s": [30.0, 30.0], "road_classes": ["B"]},
        fault={"damper_size": [0.12, 0.12], "persist_s": 60.0},
    )
    assert spec.fault.persist_s == 60.0
    first = fleet_run.draw_follow_up(spec, 0, 1, {"component": "Bs3", "change": -0.12}, 45.0)
    again = fleet_run.draw_follow_up(spec, 0, 1, {"component": "Bs3", "change": -0.12}, 45.0)
    assert first.params == again.params  # deterministic, its own stream
    f = first.scenario.faults[0]
    assert f.component == "Bs3" and f.change == -0.12 and f.start_s == 0.0  # there from the first instant
    assert first.params["duration_s"] <= 45.0 and first.params["noise_seed"] != draw_trip(spec, 0).params["noise_seed"]
    with pytest.raises(ValueError, match="k >= 1"):
        fleet_run.draw_follow_up(spec, 0, 0, {"component": "Bs3", "change": -0.12}, 45.0)
    _, cal = fleet_run.learn_car(spec, 0)
    rec = fleet_run.execute_trip(spec, 0, cal)
    assert rec["status"] == "ok", rec.get("traceback")
    ep = rec["outcome"]["episode"]
    driven = rec["params"]["duration_s"] - rec["params"]["onset_s"]
    if ep["confirmed_s"] is None:  # not confirmed in the trip: follow-ups until persist_s of driving
        assert ep["follow_ups"] and ep["driving_s"] >= 60.0 - 1e-6
    assert ep["drives"] == 1 + len(ep["follow_ups"])
    assert all(f["evidence_carried"] for f in ep["follow_ups"])
    assert ep["driving_s"] == pytest.approx(driven + sum(f["duration_s"] for f in ep["follow_ups"]))
