"""The rows `make bench` prints for the campaign's throughput and the live ECU's CPU share
(tools/bench_campaign.py, tools/bench_live.py, tools/bench_all.py): figures from given
measurements, never measured here (no timing is asserted)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _tool(name: str):
    spec = importlib.util.spec_from_file_location(f"tool_{name}", ROOT / "tools" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


bench_all = _tool("bench_all")
bench_campaign = _tool("bench_campaign")
bench_live = _tool("bench_live")


def _campaign(sim_h_2: float) -> dict:
    return {
        "name": "smoke",
        "runs": 12,
        "duration_s": 10.0,
        "cpus": 2,
        "rpm_1": 20.0,
        "rpm_2": 36.0,
        "scaling": 1.8,
        "ceiling_before": 1.9,
        "ceiling_after": 2.0,
        "sim_h_per_h_1": sim_h_2 / 1.8,
        "sim_h_per_h_2": sim_h_2,
        "identical": True,
        "errors": [],
    }


@pytest.mark.parametrize("sim_h, met", [(250.0, True), (200.0, True), (28.0, False)])
def test_the_campaign_throughput_row_against_its_target(sim_h, met):
    table, _ = bench_campaign.rows(_campaign(sim_h))
    (row,) = [r for r in table if r["figure"] == "campaign, simulated hours per wall hour, 2 cores"]
    assert row["ours"] == sim_h and row["target"] == ">= 200" and row["met"] is met
    assert row["ratio"] == pytest.approx(sim_h / 200.0)
    assert len(table) == 3  # the 1 -> 2 worker rows stay


def _inside(share_200hz_pct: float = 400.0, user_s: float = 15.0, sys_s: float = 5.0) -> dict:
    ticks = 600.0
    return {
        "where": "emulated kernel (tools/vcan_vm.py)",
        "in_vm": True,
        "reference_cpu_s": [6.0, 4.0],  # mean 5.0
        "syscall_reference_cpu_s": [2.0, 2.0],
        "live": {
            "time_scale": 20.0,
            "ecu_ticks": 810,
            "ecu_overruns": 0,
            "ecu_frames_received": 6000,
            "window_wall_s": ticks * 0.005 * 20.0,
            "window_ticks": ticks,
            "window_cpu_s": user_s + sys_s,
            "window_user_s": user_s,
            "window_sys_s": sys_s,
            "cpu_per_tick_ms": 1e3 * (user_s + sys_s) / ticks,
            "share_at_scale_pct": 100.0 * (user_s + sys_s) / (ticks * 0.1),
            "share_200hz_pct": share_200hz_pct,
        },
    }


def test_the_live_share_is_scaled_by_the_measured_slowdown():
    r = bench_live.figures([0.25, 0.2, 0.3], [0.1, 0.1, 0.1], _inside(), "")
    assert r["slowdown"] == pytest.approx(5.0 / 0.25)  # inside's mean over the native median
    assert r["native_share_pct"] == pytest.approx(400.0 / 20.0)
    assert r["syscall_slowdown"] == pytest.approx(20.0)
    # user and system time scaled apart: (15 / 20 + 5 / 20) s over 600 ticks of 5 ms
    assert r["native_share_split_pct"] == pytest.approx(100.0 * (1.0 / 600.0) / 0.005)
    table, checks = bench_live.rows(r)
    measured, native = table
    assert "emulated kernel" in measured["figure"] and measured["ours"] == 400.0 and measured["met"] is None
    assert "slowdown 20.0x" in measured["note"]
    assert native["figure"] == bench_live.FIGURE and native["target"] == "<= 5 %"
    assert native["ours"] == pytest.approx(20.0) and native["met"] is False
    assert native["ratio"] == pytest.approx(5.0 / 20.0)
    assert [c["ok"] for c in checks] == [True]
    r = bench_live.figures([0.25], [0.1], _inside(share_200hz_pct=80.0), "")
    (_, native), _ = bench_live.rows(r)
    assert native["ours"] == pytest.approx(4.0) and native["met"] is True


def test_without_vcan0_the_row_says_so_and_nothing_crashes():
    r = bench_live.figures([0.3], [0.1], None, "not measured: no vcan0 here (the VM is not prepared)")
    table, checks = bench_live.rows(r)
    (row,) = table
    assert row["figure"] == bench_live.FIGURE and row["ours"] is None and not checks
    (line,) = bench_all.table_rows([{"bench": "live", "rows": table, "checks": checks}])
    assert line[0] == bench_live.FIGURE and line[-1] == "not measured: no vcan0 here (the VM is not prepared)"


def test_the_cpu_window_takes_the_samples_inside_it():
    samples = [(t, 0.1 * t, 0.01 * t) for t in (0.0, 1.0, 2.0, 3.0, 4.0)]
    wall, user, system = bench_live.window(samples, 0.5, 3.5)
    assert (wall, user, system) == pytest.approx((2.0, 0.2, 0.02))
    assert bench_live.window(samples, 0.5, 1.5) is None


def test_a_process_cpu_time_is_read_and_a_gone_process_has_none():
    user, system = bench_live.proc_cpu_s(bench_live.os.getpid())
    assert user >= 0.0 and system >= 0.0
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    assert bench_live.proc_cpu_s(child.pid) is None


def _samples(rate_of, t_end: float, step: float = 0.25) -> list[tuple[float, float, float]]:
    """CPU samples of a process using ``rate_of(t)`` of a core (90 % user, 10 % system)."""
    out, cpu, t = [], 0.0, 0.0
    while t <= t_end + 1e-9:
        out.append((t, 0.9 * cpu, 0.1 * cpu))
        cpu += rate_of(t) * step
        t += step
    return out


def test_a_steady_window_is_taken_whole():
    # --time-scale 20: one tick is 0.1 s wall; 30 % of a core = 30 ms per tick
    f = bench_live.steady_figures(_samples(lambda t: 0.3, 100.0), 0.0, 4.0, 20.0)
    assert f["window_from"] == "whole" and f["window_start_ecu_s"] == pytest.approx(bench_live.SKIP_START_S)
    assert f["cpu_per_tick_ms"] == pytest.approx(30.0)
    assert f["share_200hz_pct"] == pytest.approx(600.0) and f["share_at_scale_pct"] == pytest.approx(30.0)
    assert f["halves_cpu_per_tick_ms"] == pytest.approx([30.0, 30.0])


def test_a_start_up_cost_leaking_into_the_window_leaves_its_second_half():
    # a core's worth until 30 s wall (ECU time 1.5 s: numba's cache-load at the first tick), then 30 %
    f = bench_live.steady_figures(_samples(lambda t: 1.0 if t < 30.0 else 0.3, 100.0), 0.0, 4.0, 20.0)
    assert f["window_from"] == "second half"
    assert f["halves_cpu_per_tick_ms"][0] > bench_live.UNSTEADY_FACTOR * f["halves_cpu_per_tick_ms"][1]
    assert f["cpu_per_tick_ms"] == pytest.approx(30.0)


def test_with_vcans_refusal_is_said_in_short():
    line = (
        "with-vcan: error: cannot get vcan0: this kernel has no SocketCAN (AF_CAN socket: errno 97); the kernel "
        "has no vcan module; and the VM is not prepared in /x/.vcan-vm. To get vcan0, either create it natively"
    )
    assert bench_live.no_vcan_reason(["booting", line]) == (
        "no vcan0 here (this kernel has no SocketCAN (AF_CAN socket: errno 97)), "
        "and the VM is not prepared in /x/.vcan-vm"
    )
