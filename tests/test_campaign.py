"""The campaign: spec validation, deterministic draws, scoring, execution (local, pool, Dask), CLI.

The report's figures are tested in ``test_campaign_report.py``; here, what produces the
records they are computed from.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import signal
from pathlib import Path

import numpy as np
import pytest

from ecu_fdi.contract.errors import ConfigError
from plant_sim import model
from plant_sim.bench.campaign import run as run_mod
from plant_sim.bench.campaign.cli import main
from plant_sim.bench.campaign.execute import run_campaign
from plant_sim.bench.campaign.run import execute, score
from plant_sim.bench.campaign.spec import draw_run, load_spec, spec_from_table
from plant_sim.runner import PlantSession

ROOT = Path(__file__).resolve().parent.parent
SMOKE = ROOT / "campaigns" / "smoke.toml"

#: a small spec: 2 components, 1 faulty run each, 1 healthy run, 5 s
TINY = {
    "name": "tiny",
    "seed": 7,
    "duration_s": 5.0,
    "components": ["Ks1", "Bs3"],
    "runs_per_component": 1,
    "healthy_runs": 1,
    "fault": {"onset_s": [1.8, 2.0], "duration_s": [2.5, 3.0], "size": [0.08, 0.12]},
    "dispersion": {"m": 0.02, "Ks": 0.005},
}


def tiny(**over) -> object:
    return spec_from_table({**TINY, **over}, "tiny")


# ---- spec ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "table, message",
    [
        ({"runs": 3}, "unknown key 'runs'"),
        ({"components": ["Ks9"]}, "expected components among Ks1"),
        ({"fault": {"size": [0.2, 0.1]}}, "fault.size: expected 0.0001 <= min <= max"),
        (
            {"duration_s": 5.0, "fault": {"onset_s": [3.0, 4.0], "duration_s": [1.0, 2.0]}},
            "expected every fault to end inside the run",
        ),
        ({"road": {"classes": ["Z"]}}, "expected classes among A"),
        ({"manoeuvre": {"steering": ["drift"]}}, "expected kinds among straight"),
        ({"dispersion": {"Ks": 0.5}}, "dispersion.Ks: expected a relative 1-sigma spread"),
        ({"vehicle": "nosuch"}, "vehicle: cannot load 'nosuch'"),
    ],
)
def test_bad_specs_are_rejected_naming_the_key(table, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(".", r"\.")) as info:
        spec_from_table(table, "bad.toml")
    assert str(info.value).startswith("bad.toml: ")


def test_shipped_specs_load_and_are_balanced():
    for name, per_comp, healthy in (("smoke", 5, 16), ("full", 200, 400)):
        spec = load_spec(ROOT / "campaigns" / f"{name}.toml")
        layout = spec.layout()
        assert len(layout) == spec.n_runs == 8 * per_comp + healthy
        assert layout.count(None) == healthy
        assert all(layout.count(c) == per_comp for c in spec.components)
    assert 1000 <= load_spec(ROOT / "campaigns" / "full.toml").n_runs <= 3000


def test_the_ideal_spec_is_smoke_without_dispersion():
    smoke, ideal = _table(SMOKE), _table(ROOT / "campaigns" / "ideal.toml")
    assert all(v == 0.0 for v in ideal.pop("dispersion").values()) and any(smoke.pop("dispersion").values())
    assert {k: v for k, v in ideal.items() if k not in ("name", "description")} == {
        k: v for k, v in smoke.items() if k not in ("name", "description")
    }


def test_a_truncated_campaign_stays_balanced():
    """Every component gets its run before any component gets its second one."""
    layout = load_spec(SMOKE).layout()
    first_nine = layout[:9]
    assert sorted(c for c in first_nine if c) == sorted(load_spec(SMOKE).components) and first_nine.count(None) == 1


def test_draws_depend_only_on_spec_seed_and_index():
    spec = load_spec(SMOKE)
    a, b = draw_run(spec, 11), draw_run(load_spec(SMOKE), 11)
    assert a.params == b.params and a.seed == b.seed and a.vehicle == b.vehicle and a.scenario == b.scenario
    other = draw_run(spec, 12)
    assert other.seed != a.seed and other.params["noise_seed"] != a.params["noise_seed"]
    spec2 = spec_from_table({**_table(SMOKE), "seed": 1}, "s")
    assert draw_run(spec2, 11).params != a.params


def _table(path: Path) -> dict:
    import tomllib

    return tomllib.loads(path.read_text())


def test_draws_cover_the_spec_distributions():
    """Over the smoke campaign: sizes inside the range with both signs, roads of several
    classes and sine, every steering kind, dispersion factors around 1 with the spec's spread."""
    spec = load_spec(SMOKE)
    draws = [draw_run(spec, i).params for i in range(spec.n_runs)]
    faulty = [d for d in draws if d["component"]]
    sizes = np.array([abs(d["change"]) for d in faulty])
    assert sizes.min() >= 0.01 and sizes.max() <= 0.20
    assert any(d["change"] < 0 for d in faulty) and any(d["change"] > 0 for d in faulty)
    assert all(3.0 <= d["onset_s"] <= 4.0 and 6.0 <= d["end_s"] <= 9.0 for d in faulty)
    kinds = {d["road"]["kind"] for d in draws}
    assert kinds == {"iso8608", "sine"}
    assert len({d["road"]["class"] for d in draws if d["road"]["kind"] == "iso8608"}) >= 3
    assert {d["steering"]["kind"] for d in draws} == {"straight", "sine_steer", "steady_turn", "lane_change"}
    ks = np.array([d["dispersion"][f"Ks{i}"] for d in draws for i in range(1, 5)])
    assert abs(ks.mean() - 1.0) < 0.003 and 0.007 < ks.std() < 0.013  # spec: 1 % (224 draws)


def test_no_dispersion_means_the_nominal_vehicle_and_a_steer_from_the_lateral_acceleration():
    spec = tiny(dispersion={})
    d = draw_run(spec, 0)
    assert d.vehicle.Ks == spec.vehicle_params.Ks and d.vehicle.m == spec.vehicle_params.m
    assert d.params["change_vs_calibration"] == pytest.approx(d.params["change"])
    st = d.params["steering"]
    if st["kind"] != "straight":
        wheelbase = spec.vehicle_params.a + spec.vehicle_params.b
        assert abs(st["delta_max_rad"]) == pytest.approx(
            wheelbase * st["lateral_accel_mps2"] / d.params["speed_mps"] ** 2
        )


def test_a_run_starts_rolling_and_the_drag_torque_holds_its_speed():
    """Straight, flat road: the vehicle starts at the drawn speed (wheels at zero slip) and the
    front torque that balances the drag keeps it there (the model has no rolling resistance)."""
    spec = tiny(
        manoeuvre={"steering": ["straight"], "speed_mps": [20.0, 20.0]}, road={"classes": ["A"], "sine_fraction": 0.0}
    )
    d = draw_run(spec, 2)  # the healthy run
    flat = dataclasses.replace(
        d.scenario,
        inputs=dataclasses.replace(d.scenario.inputs, road=(d.scenario.inputs.road[0].__class__("zero"),) * 4),
    )
    plant = PlantSession(flat, noise="none", vehicle=d.vehicle, record_truth=True)
    plant.run()
    vx = plant.truth().state[:, model.IVX]
    assert vx[0] == 20.0
    assert np.max(np.abs(vx - 20.0)) < 0.02  # m/s over 5 s; without the torque it drops ~0.6 m/s


# ---- scoring -------------------------------------------------------------------------------


def _det(t, comp, cands=None, est=None, cleared=None):
    return {
        "detected_s": t,
        "dtc": "C1A10-92",
        "component": comp,
        "candidates": cands or ([comp] if comp else ["Bs1", "Bs2"]),
        "cleared_s": cleared,
        "estimated_change": est,
    }


FAULT = {"component": "Ks1", "change": -0.1, "onset_s": 3.0, "end_s": 7.0, "change_vs_calibration": -0.105}


def test_score_detection_isolation_estimate_and_false_alarms():
    out = score([_det(1.0, "Ks2"), _det(3.2, "Ks1", est=-0.08), _det(5.0, "Ks1", est=-0.1)], [], FAULT, 10.0)
    assert out["detected"] and out["isolated"] and out["reported"] == "Ks1"
    assert out["delay_s"] == pytest.approx(0.2) and out["isolation_delay_s"] == pytest.approx(0.2)
    assert out["estimated_change"] == -0.1 and out["est_error"] == pytest.approx(0.005)  # the latest estimate
    assert out["exposure_s"] == 3.0 and [fa["component"] for fa in out["false_alarms"]] == ["Ks2"]


def test_false_alarms_carry_the_named_parts_real_deviation_from_the_calibration():
    """A healthy car whose Ks2 was built 3 % soft and Bs1 1 % hard: an alarm on Ks2 is beyond the
    2 % tolerance, one on the Bs1/Bs2 candidate set is not (Bs2 is exact)."""
    dev = {c: 0.0 for c in ("Ks1", "Ks2", "Ks3", "Ks4", "Bs1", "Bs2", "Bs3", "Bs4")}
    dev.update(Ks2=-0.03, Bs1=0.01)
    out = score(
        [_det(2.0, "Ks2"), _det(4.0, None)],
        [],
        {"component": None, "deviation_vs_calibration": dev},
        10.0,
        theta_min=(0.02,) * 8,
    )
    ks2, pair = out["false_alarms"]
    assert ks2["beyond_tolerance"] and ks2["deviation"] == -0.03
    assert not pair["beyond_tolerance"] and pair["deviation"] == 0.01 and pair["candidates"] == ["Bs1", "Bs2"]


def test_score_wrong_ambiguous_missed_and_healthy():
    wrong = score([_det(3.5, None), _det(4.0, "Ks2"), _det(4.5, "Ks1")], [], FAULT, 10.0)
    assert wrong["detected"] and not wrong["isolated"] and wrong["reported"] == "Ks2" and wrong["delay_s"] == 0.5
    amb = score([_det(3.5, None)], [], FAULT, 10.0)
    assert amb["detected"] and amb["reported"] == "ambiguous"
    late = score([_det(7.5, "Ks1")], [], FAULT, 10.0)  # after the window: not a detection, not a false alarm
    assert not late["detected"] and late["reported"] is None and late["false_alarms"] == []
    healthy = score([_det(9.0, "Bs3")], [{"dtc": "U0129-87"}], {"component": None}, 10.0)
    assert healthy["exposure_s"] == 10.0 and len(healthy["false_alarms"]) == 1 and healthy["other_dtcs"]


# ---- execution -----------------------------------------------------------------------------


def test_a_large_fault_is_found_and_the_threshold_factor_governs_it():
    """A 10 % spring fault on a sine road: isolated at the design factor, within a second;
    at factor 10 the same frames give no alarm (the factor scales both limits)."""
    spec = tiny(
        components=["Ks1"],
        healthy_runs=0,
        road={"sine_fraction": 1.0},
        dispersion={},
        fault={"onset_s": [1.8, 1.8], "duration_s": [3.0, 3.0], "size": [0.1, 0.1]},
    )
    rec = execute(spec, 0, factors=(1.0, 10.0))
    assert rec["status"] == "ok", rec.get("traceback")
    by_factor = {o["factor"]: o for o in rec["sweep"]}
    assert rec["outcome"] == by_factor[1.0]
    assert by_factor[1.0]["isolated"] and by_factor[1.0]["delay_s"] < 1.0
    assert abs(by_factor[1.0]["est_error"]) < 0.03
    assert not by_factor[10.0]["detected"] and by_factor[10.0]["false_alarms"] == []
    # 5 s at 200 Hz, plus the last tick replay runs to see the final frames; one pass per factor
    assert by_factor[1.0]["ticks"] == by_factor[10.0]["ticks"] == 1001


def test_a_failing_run_is_reported_and_the_campaign_goes_on(monkeypatch):
    spec = tiny()
    real = run_mod.PlantSession

    def flaky(scenario, **kw):
        if scenario.name.endswith("run1"):
            raise FloatingPointError("integrator diverged")
        return real(scenario, **kw)

    monkeypatch.setattr(run_mod, "PlantSession", flaky)
    seen = []
    records = run_campaign(spec, workers=1, on_record=seen.append)
    assert [r["index"] for r in records] == [0, 1, 2] and len(seen) == 3
    bad = records[1]
    assert bad["status"] == "error" and bad["error"] == "FloatingPointError: integrator diverged"
    assert bad["seed"] == draw_run(spec, 1).seed and "flaky" in bad["traceback"]
    assert records[0]["status"] == records[2]["status"] == "ok"


def test_a_run_whose_process_dies_is_reported_and_the_others_complete(monkeypatch):
    """A run that kills its worker process (as a segfault or the OOM killer would) is an
    error record naming how it died; the other runs, before and after it, complete."""
    spec = tiny()
    real = run_mod.PlantSession

    def fatal(scenario, **kw):
        if scenario.name.endswith("run1"):
            os.kill(os.getpid(), signal.SIGKILL)
        return real(scenario, **kw)

    monkeypatch.setattr(run_mod, "PlantSession", fatal)  # the forked workers inherit it
    records = run_campaign(spec, workers=2)
    assert [r["index"] for r in records] == [0, 1, 2]
    assert records[1]["status"] == "error"
    assert records[1]["error"] == "worker process died while running it (killed by SIGKILL)"
    assert records[0]["status"] == records[2]["status"] == "ok"


def test_a_process_pool_gives_the_records_of_one_process():
    spec = tiny()
    local = run_campaign(spec, workers=1)
    pooled = run_campaign(spec, workers=2)
    assert json.dumps(pooled, sort_keys=True) == json.dumps(local, sort_keys=True)
    assert all(r["status"] == "ok" for r in local)


ONLY = "0-3,8,17,26,35"  # four faulty and four healthy runs of smoke.toml (healthy: i % 9 == 8)


def test_dask_cluster_gives_the_local_pools_results(tmp_path):
    """smoke.toml through --scheduler on a LocalCluster (processes, loopback) and on the local
    pool: the same runs.jsonl byte for byte, the same summary.json. Eight of its runs (faulty
    and healthy): the whole spec took two minutes of the suite for the same comparison."""
    distributed = pytest.importorskip(
        "distributed", reason="Dask's distributed is an optional extra: pip install '.[cluster]'"
    )
    with distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
        silence_logs=logging.ERROR,
    ) as cluster:
        dask = [str(SMOKE), "--only", ONLY, "--out", str(tmp_path / "dask"), "-q"]
        assert main([*dask, "--scheduler", cluster.scheduler_address]) == 0
    assert main([str(SMOKE), "--only", ONLY, "--out", str(tmp_path / "local"), "--workers", "2", "-q"]) == 0
    for name in ("runs.jsonl", "summary.json"):
        assert (tmp_path / "dask" / name).read_bytes() == (tmp_path / "local" / name).read_bytes(), name
    runs = [json.loads(line) for line in (tmp_path / "local" / "runs.jsonl").read_text().splitlines()]
    assert [r["index"] for r in runs] == [0, 1, 2, 3, 8, 17, 26, 35]
    assert load_spec(SMOKE).n_runs == 56 and {r["params"]["component"] is None for r in runs} == {True, False}
    assert all(r["status"] == "ok" for r in runs)


# ---- command line --------------------------------------------------------------------------


def test_cli_bad_input_exits_2_with_a_message(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nruns_per_componentt = 3\n')
    assert main([str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "unknown key 'runs_per_componentt'" in capsys.readouterr().err
    assert main([str(SMOKE), "--out", str(tmp_path / "o"), "--only", "999"]) == 2
    assert "--only: expected run indices 0..55" in capsys.readouterr().err
    assert main([str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o")]) == 2
    with pytest.raises(SystemExit) as info:
        main([str(SMOKE), "--out", str(tmp_path / "o"), "--workers", "0"])
    assert info.value.code == 2
    assert main([str(SMOKE), "--out", str(tmp_path / "o"), "--scheduler", "tcp://127.0.0.1:1", "-q"]) == 2
    assert "cannot reach the Dask scheduler" in capsys.readouterr().err


def test_cli_reruns_one_run_and_keeps_a_previous_report(tmp_path, capsys):
    spec_path = tmp_path / "tiny.toml"
    spec_path.write_text(
        'name = "tiny"\nseed = 7\nduration_s = 5.0\ncomponents = ["Ks1", "Bs3"]\n'
        "runs_per_component = 1\nhealthy_runs = 1\n"
        "[fault]\nonset_s = [1.8, 2.0]\nduration_s = [2.5, 3.0]\nsize = [0.08, 0.12]\n"
    )
    out = tmp_path / "rep"
    assert main([str(spec_path), "--out", str(out), "--workers", "1", "-q"]) == 0
    runs = [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines()]
    assert [r["index"] for r in runs] == [0, 1, 2]
    assert runs[1]["rerun"] == f"fdi-campaign {spec_path} --only 1 --out rerun-1"
    assert (out / "summary.md").exists()
    assert main([str(spec_path), "--out", str(out), "-q"]) == 2
    assert "holds a previous campaign" in capsys.readouterr().err
    again = tmp_path / "again"
    assert main([str(spec_path), "--out", str(again), "--only", "1", "--plot-runs", "-q"]) == 0
    (rerun,) = [json.loads(line) for line in (again / "runs.jsonl").read_text().splitlines()]
    assert rerun == runs[1]
    pytest.importorskip("matplotlib", reason="the plot extra: pip install '.[plot]'")
    assert (again / "run-1.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main([str(spec_path), "--out", str(tmp_path / "p"), "--plot-runs", "-q"]) == 2
    assert "--plot-runs: expected --only" in capsys.readouterr().err


def test_the_plotted_rerun_is_the_same_run(tmp_path):
    """plot_run replays with the residual monitor on: the outcome equals the campaign's."""
    pytest.importorskip("matplotlib", reason="the plot extra: pip install '.[plot]'")
    spec = tiny()
    rec = execute(spec, 0)
    outcome = run_mod.plot_run(spec, 0, tmp_path / "run-0.png")
    assert {k: v for k, v in rec["outcome"].items() if k not in ("factor", "ticks", "frames_in")} == outcome


def test_cli_calibration_replaces_the_specs_and_the_rerun_says_so(tmp_path, capsys):
    spec_path = tmp_path / "tiny.toml"
    spec_path.write_text(
        'name = "tiny"\nseed = 7\nduration_s = 5.0\ncomponents = ["Ks1"]\n'
        "runs_per_component = 1\nhealthy_runs = 0\n"
        "[fault]\nonset_s = [1.8, 2.0]\nduration_s = [2.5, 3.0]\nsize = [0.15, 0.15]\n"
    )
    # a calibration that tolerates 50 % changes: a 15 % spring change is no fault to it
    text = (ROOT / "ecu_fdi" / "core" / "calibrations" / "default.toml").read_text()
    blind = tmp_path / "blind.toml"
    tolerant = text.replace("theta_min = [0.02, 0.02, 0.02, 0.02, 0.02, 0.02, 0.02, 0.02]", "theta_min = [0.5] * 8")
    blind.write_text(tolerant.replace("[0.5] * 8", "[" + ", ".join(["0.5"] * 8) + "]"))
    assert blind.read_text() != text
    out, out_blind = tmp_path / "rep", tmp_path / "rep-blind"
    assert main([str(spec_path), "--out", str(out), "--workers", "1", "-q"]) == 0
    assert main([str(spec_path), "--out", str(out_blind), "--workers", "1", "-q", "--calibration", str(blind)]) == 0
    (run,) = [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines()]
    (run_blind,) = [json.loads(line) for line in (out_blind / "runs.jsonl").read_text().splitlines()]
    assert run["outcome"]["isolated"] and not run_blind["outcome"]["detected"]
    assert run_blind["rerun"] == f"fdi-campaign {spec_path} --calibration {blind} --only 0 --out rerun-0"
    assert main([str(spec_path), "--out", str(tmp_path / "x"), "-q", "--calibration", str(tmp_path / "none.toml")]) == 2
    assert "calibration: cannot load" in capsys.readouterr().err
