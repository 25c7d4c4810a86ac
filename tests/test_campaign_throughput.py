"""fdi-campaign's throughput line: the simulated driving time it prints is the sum of what its
runs drove (a count from the records, never a timing: wall times are not asserted)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from plant_sim.bench.campaign.cli import main, simulated_seconds

LINE = re.compile(
    r"fdi-campaign: throughput: (?P<sim>[0-9.]+) s = (?P<sim_h>[0-9.]+) h simulated driving in "
    r"(?P<wall>[0-9.]+) s = [0-9.]+ h wall: (?P<rate>[0-9.]+|—) sim-h per wall-h \((?P<where>[^)]*\)?)\)"
)

TINY_CAMPAIGN = """\
name = "tiny"
seed = 7
duration_s = 5.0
components = ["Ks1", "Bs3"]
runs_per_component = 1
healthy_runs = 1
[fault]
onset_s = [1.8, 2.0]
duration_s = [2.5, 3.0]
size = [0.08, 0.12]
"""

TINY_FLEET = """\
name = "tiny-fleet"
seed = 11
[fleet]
cars = 1
trips_per_car = 2
healthy_fraction = 0.5
[learn]
method = "truth"
duration_s = 20.0
[trip]
duration_s = [20.0, 25.0]
road_classes = ["B"]
[fault]
onset_s = [5.0, 8.0]
min_duration_s = 10.0
persist_s = 15.0
"""


def _line(err: str) -> re.Match:
    (match,) = [m for m in (LINE.search(line) for line in err.splitlines()) if m]
    return match


def _jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_a_campaign_prints_the_driving_time_its_runs_simulated(tmp_path, capsys):
    spec_path = tmp_path / "tiny.toml"
    spec_path.write_text(TINY_CAMPAIGN)
    out = tmp_path / "out"
    assert main([str(spec_path), "--out", str(out), "--workers", "1", "-q"]) == 0
    m = _line(capsys.readouterr().err)
    runs = _jsonl(out / "runs.jsonl")
    assert len(runs) == 3 and all(r["status"] == "ok" for r in runs)
    assert float(m["sim"]) == pytest.approx(3 * 5.0)  # three runs of the spec's 5 s
    assert float(m["sim_h"]) == pytest.approx(15.0 / 3600.0, abs=1e-4)
    assert m["where"].startswith("1 worker on ")


def test_a_fleet_counts_its_trips_and_their_follow_up_drives(tmp_path, capsys):
    spec_path = tmp_path / "fleet.toml"
    spec_path.write_text(TINY_FLEET)
    out = tmp_path / "out"
    assert main([str(spec_path), "--out", str(out), "--workers", "1", "-q"]) in (0, 1)
    m = _line(capsys.readouterr().err)
    trips = _jsonl(out / "runs.jsonl")
    assert len(trips) == 2 and all(r["status"] == "ok" for r in trips)
    driven = sum(r["params"]["duration_s"] for r in trips)
    driven += sum(
        f["duration_s"] for r in trips for f in (r["outcome"].get("episode") or {}).get("follow_ups", [])
    )  # learning "truth" drives nothing
    assert float(m["sim"]) == pytest.approx(driven, abs=0.05)


def test_what_counts_as_simulated():
    class Spec:
        duration_s = 10.0

    runs = [
        {"index": 0, "status": "ok", "params": {"component": None}},
        {"index": 1, "status": "error", "params": None},  # how far it got is not recorded
        {"index": 2, "status": "ok", "params": {"component": "Ks1"}, "outcome": {}},
    ]
    assert simulated_seconds(runs, Spec()) == 20.0
    follow_up = {"episode": {"follow_ups": [{"duration_s": 40.0}]}}
    trips = [
        {"status": "ok", "params": {"duration_s": 61.5}, "outcome": follow_up},
        {"status": "ok", "params": {"duration_s": 70.0}, "outcome": {}},
        {"status": "error", "params": {"duration_s": 80.0}},  # its car was not learned: never driven
    ]
    drive = {"learn_drive": {"duration_s": 600.0}}
    cars = [
        {"car": 0, "status": "ok", "learn": {"method": "ecu"}, "params": drive},
        {"car": 1, "status": "not_learned", "learn": {"method": "ecu"}, "params": drive},  # driven, not adopted
        {"car": 2, "status": "ok", "learn": {"method": "truth"}, "params": drive},  # nothing driven
        {"car": 3, "status": "error", "params": None},
    ]
    assert simulated_seconds(trips, None, cars) == pytest.approx(61.5 + 40.0 + 70.0 + 2 * 600.0)
    with pytest.raises(ValueError, match="no duration"):
        simulated_seconds(runs[:1])
