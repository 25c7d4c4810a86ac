"""The campaign report: its figures against hand-computed values, on hand-made records
(with the fields of :func:`plant_sim.bench.campaign.run.execute`), and one report of real runs."""

from __future__ import annotations

import json
import math
import sys

import pytest
from scipy import stats

from plant_sim.bench.campaign import plots
from plant_sim.bench.campaign.report import ReportError, poisson_upper, summarise, wilson, write_report
from plant_sim.bench.campaign.spec import spec_from_table

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TIMING = {"workers": 2, "scheduler": None, "wall_s": 63.2, "runs_per_min": 45.6}


def make_spec(**table):
    base = {
        "name": "t",
        "duration_s": 10.0,
        "components": ["Ks1", "Bs2"],
        "runs_per_component": 4,
        "healthy_runs": 2,
        "fault": {"size": [0.01, 0.20], "onset_s": [3.0, 3.0], "duration_s": [4.0, 4.0]},
    }
    base.update(table)
    return spec_from_table(base, "t")


def alarm(component="Ks1", candidates=None, t=1.0, dtc="C1001"):
    return {
        "t": t,
        "dtc": dtc,
        "component": component,
        "candidates": list(candidates) if candidates is not None else [component],
    }


def outcome(
    component,
    detected=False,
    delay=None,
    isolated=False,
    iso_delay=None,
    reported=None,
    est_error=None,
    false_alarms=(),
    exposure_s=None,
    factor=1.0,
    onset=3.0,
    duration_s=10.0,
):
    return {
        "factor": factor,
        "detected": detected,
        "delay_s": delay,
        "isolated": isolated,
        "isolation_delay_s": iso_delay,
        "reported": reported,
        "estimated_change": None if est_error is None else 0.0,
        "est_error": est_error,
        "exposure_s": (duration_s if component is None else onset) if exposure_s is None else exposure_s,
        "false_alarms": list(false_alarms),
        "detections": [],
        "other_dtcs": [],
        "ticks": 2001,
        "frames_in": 16000,
    }


def record(index, component=None, change=None, road="A", steering="straight", sweep=None, **kw):
    """A run record as run.execute writes it (ok), its outcome built by :func:`outcome`."""
    params = {
        "component": component,
        "change": change,
        "onset_s": 3.0 if component else None,
        "end_s": 7.0 if component else None,
        "change_vs_calibration": change,
        "road": {"kind": "sine", "inputs": "paper"}
        if road == "sine"
        else {"kind": "iso8608", "class": road, "seeds": [1, 2]},
        "speed_mps": 15.0,
        "steering": {"kind": steering, "delta_max_rad": 0.0, "lateral_accel_mps2": 0.0, "start_s": None},
        "noise": "default",
        "noise_seed": 7,
        "dispersion": {},
    }
    rec = {
        "index": index,
        "seed": 1000 + index,
        "kind": "fault" if component else "healthy",
        "params": params,
        "status": "ok",
        "outcome": outcome(component, **kw),
    }
    if sweep is not None:
        rec["sweep"] = sweep
    return rec


def error_record(index, message="RuntimeError: boom"):
    return {
        "index": index,
        "seed": 1000 + index,
        "kind": None,
        "params": None,
        "status": "error",
        "error": message,
        "traceback": "Traceback ...",
    }


def hit(index, component, change, delay=0.5, iso=True, est_error=0.01, **kw):
    return record(
        index,
        component,
        change,
        detected=True,
        delay=delay,
        isolated=iso,
        iso_delay=delay if iso else None,
        reported=component if iso else "ambiguous",
        est_error=est_error if iso else None,
        **kw,
    )


def miss(index, component, change, **kw):
    return record(index, component, change, **kw)


# ---- statistics --------------------------------------------------------------------------------


def test_wilson_against_hand_computed_values():
    z = stats.norm.ppf(0.975)
    # 3 of 4: centre (0.75 + z^2/8) / (1 + z^2/4), half z/(1 + z^2/4) sqrt(0.75*0.25/4 + z^2/64)
    d = 1 + z * z / 4
    centre, half = (0.75 + z * z / 8) / d, z / d * math.sqrt(0.75 * 0.25 / 4 + z * z / 64)
    lo, hi = wilson(3, 4)
    assert (lo, hi) == pytest.approx((centre - half, centre + half), abs=1e-12)
    assert (lo, hi) == pytest.approx((0.3006, 0.9544), abs=1e-4)
    assert wilson(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson(1, 1) == pytest.approx((0.2065, 1.0), abs=1e-4)
    assert wilson(0, 0) is None


def test_poisson_upper_bound_for_zero_events_is_about_three_over_hours():
    assert poisson_upper(0, 2.0) == pytest.approx(stats.chi2.ppf(0.95, 2) / 2 / 2.0)
    assert poisson_upper(0, 1.0) == pytest.approx(2.9957, abs=1e-4)
    assert poisson_upper(3, 1.0) == pytest.approx(7.7537, abs=1e-4)  # the classic Poisson table value
    assert poisson_upper(0, 0.0) is None


# ---- summarise ----------------------------------------------------------------------------------


def campaign_records():
    """Ks1: 3 of 4 detected, 2 isolated; Bs2: 1 of 4 detected (ambiguous); 2 healthy runs, one with
    two false alarms (Ks1 and an ambiguous Ks2/Bs2); one pre-onset false alarm in a faulty run;
    one failed run."""
    return [
        hit(0, "Ks1", -0.10, delay=0.2, est_error=0.02),
        hit(1, "Bs2", 0.15, delay=1.0, iso=False),
        hit(2, "Ks1", 0.05, delay=0.4, est_error=-0.04),
        record(3, false_alarms=[alarm("Ks1", t=2.0), alarm(None, ["Ks2", "Bs2"], t=5.0)], road="sine"),
        record(4, "Ks1", -0.03, detected=True, delay=0.6, reported="Ks2"),
        miss(5, "Bs2", -0.02, false_alarms=[alarm("Bs2", t=1.0)]),
        error_record(6),
        miss(7, "Ks1", 0.02, steering="sine_steer"),
        miss(8, "Bs2", 0.04),
        miss(9, "Bs2", 0.06),
        record(10, road="B"),
    ]


def test_rates_delays_and_estimate_errors_per_component():
    s = summarise(make_spec(), campaign_records())
    assert s["runs"] == {"total": 11, "ok": 10, "failed": 1, "faulty": 8, "healthy": 2}
    ks1, bs2 = s["components"]["Ks1"], s["components"]["Bs2"]
    assert list(s["components"]) == ["Ks1", "Bs2"]
    assert ks1["detection"]["n"] == 4 and ks1["detection"]["k"] == 3 and ks1["detection"]["rate"] == 0.75
    assert ks1["detection"]["ci95"] == pytest.approx(list(wilson(3, 4)))
    assert ks1["isolation"]["k"] == 2 and ks1["isolation"]["rate"] == 0.5
    assert ks1["isolation"]["ci95"] == pytest.approx([0.1500, 0.8500], abs=1e-4)
    assert bs2["detection"]["rate"] == 0.25 and bs2["isolation"]["rate"] == 0.0
    # delays over detected runs: 0.2, 0.4, 0.6 -> median 0.4, p95 = 0.4 + 0.9 * 0.2 (linear)
    assert ks1["delay_s"] == pytest.approx({"n": 3, "median": 0.4, "p95": 0.58})
    assert ks1["isolation_delay_s"] == pytest.approx({"n": 2, "median": 0.3, "p95": 0.39})
    assert bs2["isolation_delay_s"] == {"n": 0, "median": None, "p95": None}
    # est_error +2 and -4 percentage points: bias -1, median |error| 3
    assert ks1["est_error_pp"] == pytest.approx({"n": 2, "bias": -1.0, "median_abs": 3.0})
    assert bs2["est_error_pp"] == {"n": 0, "bias": None, "median_abs": None}


def test_false_alarms_rate_bound_families_and_names():
    s = summarise(make_spec(), campaign_records())
    fa = s["false_alarms"]
    # exposure: 2 healthy runs of 10 s + 8 ok faulty runs of 3 s before onset
    assert fa["exposure_s"] == pytest.approx(44.0)
    hours = 44.0 / 3600.0
    assert fa["all"]["events"] == 3
    assert fa["all"]["per_hour"] == pytest.approx(3 / hours)
    assert fa["all"]["upper95_per_hour"] == pytest.approx(stats.chi2.ppf(0.95, 8) / 2 / hours)
    # Ks1 and Ks2/Bs2 are spring alarms; Ks2/Bs2 and Bs2 are damper alarms
    assert fa["spring"]["events"] == 2 and fa["damper"]["events"] == 2
    assert fa["named"] == [
        {"label": "Bs2", "count": 1},
        {"label": "Ks1", "count": 1},
        {"label": "ambiguous: Ks2/Bs2", "count": 1},
    ]


def test_zero_false_alarms_bound_is_2_996_over_hours():
    recs = [record(0), record(1), hit(2, "Ks1", 0.1)]
    s = summarise(make_spec(), recs)
    hours = (10 + 10 + 3) / 3600.0
    assert s["false_alarms"]["all"]["events"] == 0
    assert s["false_alarms"]["all"]["upper95_per_hour"] == pytest.approx(stats.chi2.ppf(0.95, 2) / 2 / hours)
    assert s["false_alarms"]["all"]["upper95_per_hour"] * hours == pytest.approx(2.9957, abs=1e-4)


def test_confusion_counts():
    s = summarise(make_spec(), campaign_records())
    conf = s["confusion"]
    assert conf["rows"] == ["Ks1", "Bs2", "healthy"]
    assert conf["columns"] == ["Ks1", "Ks2", "Ks3", "Ks4", "Bs1", "Bs2", "Bs3", "Bs4", "ambiguous", "none"]
    table = {row: dict(zip(conf["columns"], counts)) for row, counts in zip(conf["rows"], conf["counts"])}
    assert {k: v for k, v in table["Ks1"].items() if v} == {"Ks1": 2, "Ks2": 1, "none": 1}
    assert {k: v for k, v in table["Bs2"].items() if v} == {"ambiguous": 1, "none": 3}
    # healthy: run 3 has a Ks1 and an ambiguous false alarm, run 10 none
    assert {k: v for k, v in table["healthy"].items() if v} == {"Ks1": 1, "ambiguous": 1, "none": 1}
    assert sum(conf["counts"][0]) == 4 and sum(conf["counts"][1]) == 4


def test_error_records_are_excluded_and_listed():
    recs = campaign_records()
    s_with = summarise(make_spec(), recs)
    s_without = summarise(make_spec(), [r for r in recs if r["status"] == "ok"])
    for key in ("components", "false_alarms", "confusion", "smallest_change"):
        assert s_with[key] == s_without[key]
    assert s_with["failed"] == [{"index": 6, "seed": 1006, "error": "RuntimeError: boom", "rerun": None}]
    assert s_without["failed"] == []


def test_per_road_and_steering():
    s = summarise(make_spec(), campaign_records())
    road = {g["group"]: g for g in s["by_road"]}
    assert sorted(road) == ["A", "B", "sine"]
    assert road["A"]["detection"]["n"] == 8 and road["A"]["detection"]["k"] == 4
    assert road["sine"]["false_alarms"] == 2 and road["sine"]["detection"]["n"] == 0
    steer = {g["group"]: g for g in s["by_steering"]}
    assert steer["sine_steer"]["detection"]["rate"] == 0.0 and steer["sine_steer"]["detection"]["n"] == 1


def sized_records(component, sizes, detected_above, start=0):
    """One run per size, detected (and isolated) iff |size| > detected_above; signs alternate."""
    out = []
    for k, size in enumerate(sizes):
        change = size if k % 2 else -size
        i = start + k
        out.append(hit(i, component, change) if size > detected_above else miss(i, component, change))
    return out


def test_smallest_change_detected_in_95_percent():
    # bins over [1 %, 20 %] (6 log-spaced): edges 1, 1.65, 2.71, 4.47, 7.37, 12.1, 20 %
    spec = make_spec(components=["Ks1"], runs_per_component=36, healthy_runs=0)
    edges = [0.01 * 20 ** (k / 6) for k in range(7)]
    # 6 runs per bin at its geometric centre; detection only above 5 % (bins 4 and 5, and 7.37 %+ ...)
    centres = [math.sqrt(edges[k] * edges[k + 1]) for k in range(6)]
    sizes = [c for c in centres for _ in range(6)]
    s = summarise(spec, sized_records("Ks1", sizes, detected_above=0.05))
    sc = s["smallest_change"]["Ks1"]
    assert [b["n"] for b in sc["bins"]] == [6] * 6
    assert [b["lo"] for b in sc["bins"]] == pytest.approx(edges[:-1])
    # centres: 1.28, 2.11, 3.48, 5.74, 9.46, 15.6 % -> bins 3, 4, 5 detect all
    assert [b["detection_rate"] for b in sc["bins"]] == [0, 0, 0, 1, 1, 1]
    assert sc["detected_95"] == pytest.approx(edges[3])  # 4.47 %
    assert sc["isolated_95"] == pytest.approx(edges[3])
    assert sc["detected_95_indicative"] is False

    # one miss in the top bin: 5/6 < 95 % breaks the chain from the top -> not reached
    recs = sized_records("Ks1", sizes, detected_above=0.05)
    recs[-1] = miss(recs[-1]["index"], "Ks1", recs[-1]["params"]["change"])
    sc = summarise(spec, recs)["smallest_change"]["Ks1"]
    assert sc["detected_95"] is None

    # a gap below: bins 3..5 detect, bin 1 detects too, but bin 2 does not -> still 4.47 %
    recs = sized_records("Ks1", sizes, detected_above=0.05)
    for r in recs[6:12]:
        r.update(hit(r["index"], "Ks1", r["params"]["change"]))
    sc = summarise(spec, recs)["smallest_change"]["Ks1"]
    assert [b["detection_rate"] for b in sc["bins"]] == [0, 1, 0, 1, 1, 1]
    assert sc["detected_95"] == pytest.approx(edges[3])

    # detected but not isolated above 5 %: isolation not reached
    recs = [
        hit(r["index"], "Ks1", r["params"]["change"], iso=False) if r["outcome"]["detected"] else r
        for r in sized_records("Ks1", sizes, detected_above=0.05)
    ]
    sc = summarise(spec, recs)["smallest_change"]["Ks1"]
    assert sc["detected_95"] == pytest.approx(edges[3]) and sc["isolated_95"] is None


def test_smallest_change_with_few_runs_per_bin_is_indicative():
    spec = make_spec(components=["Ks1"], runs_per_component=6, healthy_runs=0)
    edges = [0.01 * 20 ** (k / 6) for k in range(7)]
    sizes = [math.sqrt(edges[k] * edges[k + 1]) for k in range(6)]
    sc = summarise(spec, sized_records("Ks1", sizes, detected_above=0.05))["smallest_change"]["Ks1"]
    assert sc["detected_95"] == pytest.approx(edges[3])
    assert sc["detected_95_indicative"] is True


def sweep_records():
    """Factor 0.5 detects everything and has 2 false alarms (a Ks1 and a Bs1); factor 2 detects the
    largest spring fault only, no false alarm."""
    recs = []
    specs = [(0, "Ks1", 0.15), (1, "Ks1", 0.02), (2, "Bs2", 0.10), (3, "Bs2", 0.02)]
    for i, comp, change in specs:
        f05 = outcome(comp, detected=True, delay=0.1, isolated=True, iso_delay=0.1, reported=comp, factor=0.5)
        f1 = outcome(
            comp,
            detected=change > 0.05,
            delay=0.3 if change > 0.05 else None,
            factor=1.0,
            reported="ambiguous" if change > 0.05 else None,
        )
        f2 = outcome(
            comp,
            detected=comp == "Ks1" and change > 0.05,
            delay=0.5 if comp == "Ks1" and change > 0.05 else None,
            factor=2.0,
        )
        rec = record(i, comp, change, sweep=[f05, f1, f2])
        rec["outcome"] = f1
        recs.append(rec)
    f05 = outcome(None, false_alarms=[alarm("Ks1"), alarm("Bs1")], factor=0.5)
    f1 = outcome(None, factor=1.0)
    f2 = outcome(None, factor=2.0)
    rec = record(4, sweep=[f05, f1, f2])
    rec["outcome"] = f1
    return recs + [rec]


def test_roc_points_per_factor_and_family():
    spec = make_spec(runs_per_component=2, healthy_runs=1)
    s = summarise(spec, sweep_records(), factors=[0.5, 1.0, 2.0])
    hours = (4 * 3.0 + 10.0) / 3600.0
    roc = {p["factor"]: p for p in s["roc"]}
    assert sorted(roc) == [0.5, 1.0, 2.0]
    assert roc[0.5]["spring"]["detection"]["rate"] == 1.0 and roc[0.5]["damper"]["detection"]["rate"] == 1.0
    assert roc[0.5]["spring"]["events"] == 1 and roc[0.5]["spring"]["per_hour"] == pytest.approx(1 / hours)
    assert roc[0.5]["damper"]["events"] == 1
    assert roc[1.0]["spring"]["detection"]["rate"] == 0.5 and roc[1.0]["damper"]["detection"]["rate"] == 0.5
    assert roc[2.0]["spring"]["detection"]["rate"] == 0.5 and roc[2.0]["damper"]["detection"]["rate"] == 0.0
    assert roc[2.0]["spring"]["per_hour"] == 0.0
    assert roc[2.0]["spring"]["upper95_per_hour"] == pytest.approx(stats.chi2.ppf(0.95, 2) / 2 / hours)
    # the main figures are the factor-1 outcomes
    assert s["components"]["Ks1"]["detection"]["rate"] == 0.5
    assert summarise(spec, sweep_records())["roc"] is None


def test_roc_without_the_factor_in_a_record_is_a_clear_error():
    spec = make_spec(runs_per_component=2, healthy_runs=1)
    with pytest.raises(ReportError, match=r"run 0: no outcome at threshold factor 3"):
        summarise(spec, sweep_records(), factors=[1.0, 3.0])


# ---- write_report --------------------------------------------------------------------------------


def test_summary_json_is_deterministic_and_free_of_timing(tmp_path):
    spec, recs = make_spec(), campaign_records()
    a = write_report(tmp_path / "a", spec, recs, timing=TIMING)
    write_report(tmp_path / "b", spec, recs, timing={**TIMING, "wall_s": 1.0, "workers": 1})
    ja, jb = (tmp_path / "a" / "summary.json").read_bytes(), (tmp_path / "b" / "summary.json").read_bytes()
    assert ja == jb
    assert json.loads(ja) == summarise(spec, recs)
    assert json.dumps(summarise(spec, recs)) == json.dumps(summarise(spec, recs))
    assert b"wall" not in ja and b"runs_per_min" not in ja and b"workers" not in ja
    md = (tmp_path / "a" / "summary.md").read_text()
    assert "## Execution" in md and "63.2 s" in md and "45.6 runs/min" in md
    assert "sim-h" not in md  # no simulated time given
    write_report(tmp_path / "c", spec, recs, timing={**TIMING, "wall_s": 60.0, "simulated_s": 7200.0})
    assert "2.000 h of simulated driving, 120.0 sim-h per wall-h" in (tmp_path / "c" / "summary.md").read_text()
    assert (tmp_path / "c" / "summary.json").read_bytes() == ja  # timing stays out of summary.json
    assert a["files"][:2] == [str(tmp_path / "a" / "summary.md"), str(tmp_path / "a" / "summary.json")]


def test_write_report_writes_pngs_and_roc_only_with_a_sweep(tmp_path):
    pytest.importorskip("matplotlib")
    spec = make_spec(runs_per_component=2, healthy_runs=1)
    out = write_report(tmp_path / "one", spec, sweep_records(), factors=None, timing=None)
    names = ["confusion.png", "detection_vs_size.png", "delay.png"]
    for name in names:
        assert (tmp_path / "one" / name).read_bytes()[:8] == PNG_MAGIC
    assert not (tmp_path / "one" / "roc.png").exists()
    assert out["plots_skipped"] is None
    assert [p.rsplit("/", 1)[1] for p in out["files"]] == ["summary.md", "summary.json", *names]
    write_report(tmp_path / "single", spec, sweep_records(), factors=[1.0])
    assert not (tmp_path / "single" / "roc.png").exists()
    out = write_report(tmp_path / "sweep", spec, sweep_records(), factors=[0.5, 1.0, 2.0])
    assert (tmp_path / "sweep" / "roc.png").read_bytes()[:8] == PNG_MAGIC
    assert out["files"][-1].endswith("roc.png")
    assert "## ROC over the threshold factor" in (tmp_path / "sweep" / "summary.md").read_text()


def test_summary_md_overview_tables_and_failed_runs(tmp_path):
    write_report(tmp_path, make_spec(), campaign_records(), timing=None)
    md = (tmp_path / "summary.md").read_text()
    lines = md.splitlines()
    assert lines[0] == "# Campaign report: t"
    assert "- Runs: 10 ok / 1 failed of 11 executed" in md
    assert "- Healthy driving: 0.012 h (44.0 s)" in md and "- Spec seed: 0" in md
    assert "| Ks1 | 4 | 3 | 75.0 % [30.1, 95.4] | 2 | 50.0 % [15.0, 85.0] |" in md
    assert "| Ks1 | 0.400 | 0.580 | 0.300 | 0.390 | 2 | -1.0 | 3.0 |" in md
    assert "| Bs2 | 1.000 | 1.000 | — | — | 0 | — | — |" in md
    assert "| healthy | 1 | 0 | 0 | 0 | 0 | 0 | 0 | 0 | 1 | 1 |" in md
    assert "| 6 | 1006 | RuntimeError: boom | `fdi-campaign SPEC.toml --only 6 --out rerun-6` |" in md
    assert "Wilson" in md and "chi2.ppf(0.95, 2(k+1))" in md
    assert "Execution" in md and "Not recorded." in md


def test_rerun_command_uses_the_cli_record_and_the_spec_source(tmp_path):
    spec_path = tmp_path / "camp.toml"
    spec_path.write_text('name = "camp"\ncomponents = ["Ks1"]\nruns_per_component = 1\nhealthy_runs = 1\n')
    from plant_sim.bench.campaign.spec import load_spec

    spec = load_spec(spec_path)
    recs = [hit(0, "Ks1", 0.1), error_record(1)]
    write_report(tmp_path / "r", spec, recs)
    assert f"`fdi-campaign {spec_path} --only 1 --out rerun-1`" in (tmp_path / "r" / "summary.md").read_text()
    recs[1]["rerun"] = "fdi-campaign camp.toml --only 1 --out rerun-1"
    write_report(tmp_path / "r", spec, recs)
    assert "`fdi-campaign camp.toml --only 1 --out rerun-1`" in (tmp_path / "r" / "summary.md").read_text()


def test_without_matplotlib_the_report_is_written_with_a_note(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # `import matplotlib` now raises ImportError
    monkeypatch.setitem(sys.modules, "matplotlib.pyplot", None)
    assert plots.pyplot() is None
    out = write_report(tmp_path, make_spec(), campaign_records(), factors=None, timing=TIMING)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json", "summary.md"]
    md = (tmp_path / "summary.md").read_text()
    assert "Plots skipped: matplotlib is not installed" in md and "pip install '.[plot]'" in md
    assert out["plots_skipped"] == "matplotlib is not installed"
    assert [p.rsplit("/", 1)[1] for p in out["files"]] == ["summary.md", "summary.json"]


def test_unknown_reported_component_is_a_clear_error():
    recs = [record(0, "Ks1", 0.1, detected=True, delay=0.1, reported="Xs9")]
    with pytest.raises(ReportError, match=r"run 0: expected reported among .* got 'Xs9'"):
        summarise(make_spec(), recs)


# ---- real runs ----------------------------------------------------------------------------------


def test_report_of_two_real_runs(tmp_path):
    from plant_sim.bench.campaign.run import execute

    spec = spec_from_table(
        {
            "name": "tiny",
            "duration_s": 4.0,
            "components": ["Ks1"],
            "runs_per_component": 1,
            "healthy_runs": 1,
            "manoeuvre": {"steering": ["straight"]},
            "fault": {"onset_s": [1.5, 1.5], "duration_s": [2.0, 2.0]},
        },
        "tiny",
    )
    records = [execute(spec, i) for i in range(spec.n_runs)]
    assert [r["status"] for r in records] == ["ok", "ok"], [r.get("error") for r in records]
    out = write_report(tmp_path, spec, records, timing=TIMING)
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["runs"] == {"total": 2, "ok": 2, "failed": 0, "faulty": 1, "healthy": 1}
    # exposure: the healthy run whole (4 s) and the faulty run before its onset (1.5 s)
    assert s["false_alarms"]["exposure_s"] == pytest.approx(5.5)
    ks1 = s["components"]["Ks1"]
    faulty = records[0]["outcome"]
    assert ks1["detection"]["k"] == int(faulty["detected"]) and ks1["detection"]["n"] == 1
    assert sum(sum(row) for row in s["confusion"]["counts"][:1]) == 1
    n_alarms = len(faulty["false_alarms"]) + len(records[1]["outcome"]["false_alarms"])
    assert s["false_alarms"]["all"]["events"] == n_alarms
    assert (tmp_path / "summary.md").read_text().startswith("# Campaign report: tiny")
    if out["plots_skipped"] is None:
        assert (tmp_path / "confusion.png").read_bytes()[:8] == PNG_MAGIC
