#!/usr/bin/env python3
"""Benchmark: the live ECU's cost, its CPU share of one core at 200 Hz on vcan0 with the plant's full frame load.

The live ECU (``ecu-fdi run --interface socketcan --channel vcan0 --start-on-traffic``) and
the paced plant (``plant-sim run SCENARIO --interface socketcan``, every frame it sends) run
as separate processes on vcan0, as ``fdi-hil --interface socketcan`` starts them. This
machine's kernel has no CAN, so that part runs through ``tools/with-vcan`` (natively where
vcan0 exists, else in the emulated kernel of tools/vcan_vm.py, qemu TCG, where Python
computes many times slower). The figures:

* **CPU per tick**: the ECU process's user + system time (``/proc/PID/stat``, every thread:
  the loop, the receive Notifier, the UDS server) sampled every 0.25 s, over a window of
  ECU time from 1 s after the plant's first frame to 0.25 s before its last (start-up,
  imports and the report at the end excluded; its second half alone when its first half
  costs more than 1.25x per tick: a start-up cost leaking in, see :func:`steady_figures`),
  divided by the ticks in that window (its length over ``dt * X`` at ``--time-scale X``;
  the report's overruns say whether any was skipped). In the emulated kernel the plant
  cannot keep real time, so both run X times slower (default X = 20, as
  tests/test_hil_vcan.py): the frame load per tick is the same.
* **share of one core at 200 Hz** = CPU per tick / 5 ms, first as measured where it ran
  (the VM), then scaled to native by the emulator's **slowdown**: the CPU time of the same
  CPU-bound reference, the ECU's offline replay (``ecu_fdi.shell.replay``, in-process) of
  tests/golden/plant_short.log (2 s, 400 ticks), inside (once just before the live run,
  once just after: their mean) over natively on this machine (the median of 3 just
  before the VM boots and 3 just after it ends). Native share = VM share / slowdown; target <= 5 %
  (docs/architecture.md#performance-targets). Where vcan0 is native the slowdown is
  measured too (about 1). A second estimate scales the ECU's system time apart, by the
  slowdown of a kernel-bound reference (AF_UNIX datagrams sent and received in-process):
  the emulator may slow the kernel's work (socket reads, timers) otherwise than Python's.

The host's other load slows the emulator (its vCPUs are host threads); the slowdown is
measured around the live run for that reason, and the load averages are printed. Without
vcan0 and without the VM, the figure's row says so (exit 0: a figure that cannot be had
here is not a crash). Prints figures; asserts nothing.

    .venv/bin/python tools/bench_live.py [--scenario TOML] [--time-scale X] [--json PATH]

(``--inside``: the part run through tools/with-vcan; FDI_VCAN_VM_DIR names the VM folder.)
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # run as a script from anywhere

CHANNEL = "vcan0"
DT = 0.005  # the ECU's step (calibration ecu.dt): 200 Hz
TARGET_PCT = 5.0  # of one core, native
SCENARIO = ROOT / "tests" / "files" / "vcan_hil.toml"  # 4 s of the plant's full frame set
REFERENCE = ROOT / "tests" / "golden" / "plant_short.log"
IN_VM = os.environ.get("FDI_VCAN_VM") == "1"
WITH_VCAN = ROOT / "tools" / "with-vcan"
EXIT_NO_VCAN = 69  # tools/with-vcan: no vcan0 to be had here
SKIP_START_S = 1.0  # ECU time skipped after the plant's first frame
UNSTEADY_FACTOR = 1.25  # a first half of the window this much dearer per tick than the second: not steady
SKIP_END_S = 0.25  # ... and before its last
SAMPLE_S = 0.25  # wall time between two samples of the ECU's CPU time
SYSCALL_PAIRS = 20_000  # datagrams of the kernel-bound reference
FIGURE = "live ECU CPU share of one core at 200 Hz, native (scaled)"


# =========================================================================================
# the reference: the ECU's offline replay of a fixed trace, CPU time
# =========================================================================================
def reference_cpu_s(repeat: int) -> list[float]:
    """CPU seconds of ``repeat`` replays of :data:`REFERENCE` through a fresh ECU, in this process
    (after an untimed replay of its first quarter: lazy imports, first calls)."""
    from ecu_fdi.contract.logio import read_trace
    from ecu_fdi.core.ecu import Ecu
    from ecu_fdi.shell.replay import replay

    frames = list(read_trace(REFERENCE))
    replay(frames[: len(frames) // 4], Ecu(), keep_frames=False, monitor_residuals=False)
    out = []
    for _ in range(repeat):
        ecu = Ecu()
        t0 = time.process_time()
        replay(frames, ecu, keep_frames=False, monitor_residuals=False)
        out.append(time.process_time() - t0)
    return out


# =========================================================================================
# inside: the live run on vcan0
# =========================================================================================
def syscall_reference_cpu_s(n: int = SYSCALL_PAIRS) -> float:
    """CPU seconds of ``n`` 16-byte datagrams sent and received over an AF_UNIX socket pair in
    this process: a kernel-bound reference, for the system-time part of the ECU's cost."""
    import socket

    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    payload = bytes(16)
    with a, b:
        t0 = time.process_time()
        for _ in range(n):
            a.send(payload)
            b.recv(64)
        return time.process_time() - t0


def proc_cpu_s(pid: int) -> tuple[float, float] | None:
    """(user, system) CPU seconds of process ``pid`` (all its threads), None once it is gone."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
            stat = fh.read()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2 :].split()  # after "pid (comm) "; fields[0] is the state
    tck = os.sysconf("SC_CLK_TCK")
    return int(fields[11]) / tck, int(fields[12]) / tck


def window(samples: list[tuple[float, float, float]], start: float, end: float) -> tuple[float, float, float] | None:
    """(wall s, user CPU s, system CPU s) between the first sample at or after ``start`` and the
    last at or before ``end`` (samples: (epoch time, user s, system s)); None with fewer than
    two samples there."""
    inside = [s for s in samples if start <= s[0] <= end]
    if len(inside) < 2:
        return None
    (t_a, u_a, s_a), (t_b, u_b, s_b) = inside[0], inside[-1]
    return t_b - t_a, u_b - u_a, s_b - s_a


def live_run(scenario: Path, scale: float, tmp: Path) -> dict:
    """The ECU and the paced plant on vcan0; the ECU's CPU over its steady window."""
    from plant_sim.bench import processes
    from plant_sim.scenario import load_scenario

    duration = load_scenario(scenario).duration_s
    if duration - SKIP_START_S - SKIP_END_S < 1.0:
        raise SystemExit(f"bench_live: error: {scenario}: expected a scenario of >= 2.25 s, got {duration:g} s")
    ns = SimpleNamespace(interface="socketcan", channel=CHANNEL, time_scale=scale, calibration=None)
    report = tmp / "ecu.json"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    samples: list[tuple[float, float, float]] = []
    ecu = processes.start_ecu(ns, report, env)  # returns once it says it is running
    plant = None
    try:
        with open(tmp / "plant.txt", "w+", encoding="utf-8") as plant_out:
            plant = subprocess.Popen(
                processes.plant_command(ns, scenario), env=env, stdout=plant_out, stderr=subprocess.STDOUT
            )
            while plant.poll() is None:
                if ecu.poll() is not None:
                    raise SystemExit(f"bench_live: error: the ECU ended during the run: {processes.stop_process(ecu)}")
                cpu = proc_cpu_s(ecu.pid)
                if cpu is not None:
                    samples.append((time.time(), *cpu))
                time.sleep(SAMPLE_S)
            plant_out.seek(0)
            plant_text = plant_out.read().strip()
        if plant.returncode != 0:
            raise SystemExit(f"bench_live: error: plant-sim failed ({plant.returncode}): {plant_text}")
    finally:
        ecu_text = processes.stop_process(ecu)
        if plant is not None and plant.poll() is None:
            processes.stop_process(plant)
    if not report.exists():
        raise SystemExit(f"bench_live: error: the ECU wrote no report: {ecu_text}")
    rep = json.loads(report.read_text())
    stamp0 = rep.get("stamp0")  # epoch time of ECU time 0: the plant's first frame (kernel stamp)
    out = {
        "scenario": str(scenario.relative_to(ROOT) if scenario.is_relative_to(ROOT) else scenario),
        "duration_s": duration,
        "time_scale": scale,
        "samples": len(samples),
        "ecu_ticks": rep.get("ticks"),
        "ecu_overruns": rep.get("overruns"),
        "ecu_late_ticks": rep.get("late_ticks"),
        "ecu_max_late_s": rep.get("max_late_s"),
        "ecu_frames_received": (rep.get("frames") or {}).get("received"),
        "ecu_send_errors": rep.get("send_errors"),
        "plant_deadline_overruns": next(
            (ln for ln in plant_text.splitlines() if ln.startswith("deadline overruns")), None
        ),
        "window_wall_s": None,
    }
    if stamp0 is not None:
        out.update(steady_figures(samples, stamp0, duration, scale))
    return out


def steady_figures(samples: list[tuple[float, float, float]], stamp0: float, duration: float, scale: float) -> dict:
    """The ECU's CPU over its steady window (ECU time ``SKIP_START_S .. duration - SKIP_END_S``).

    Steady? The CPU per tick of each half of that window is compared: a start-up cost that
    leaked in (numba's cache-load at the first tick takes many seconds in the emulated
    kernel) makes the first half dearer. When it is dearer by more than
    :data:`UNSTEADY_FACTOR`, the window is its second half alone (``window_from``)."""
    start, end = stamp0 + SKIP_START_S * scale, stamp0 + (duration - SKIP_END_S) * scale
    mid = (start + end) / 2
    halves = [window(samples, start, mid), window(samples, mid, end)]
    out: dict = {"window_from": "whole"}
    if all(h is not None and h[0] > 0 for h in halves):
        per_tick = [1e3 * (h[1] + h[2]) / (h[0] / (DT * scale)) for h in halves]
        out["halves_cpu_per_tick_ms"] = per_tick
        if per_tick[0] > UNSTEADY_FACTOR * per_tick[1]:
            start, out["window_from"] = mid, "second half"
    w = window(samples, start, end)
    if w is None:
        return out
    wall, user, system = w
    cpu = user + system
    ticks = wall / (DT * scale)
    out.update(
        window_start_ecu_s=(start - stamp0) / scale,
        window_wall_s=wall,
        window_cpu_s=cpu,
        window_user_s=user,
        window_sys_s=system,
        window_ticks=ticks,
        cpu_per_tick_ms=1e3 * cpu / ticks,
        share_at_scale_pct=100.0 * cpu / wall,  # of one core, at --time-scale X
        share_200hz_pct=100.0 * cpu / ticks / DT,  # of one core, were it to keep 200 Hz real time here
    )
    return out


def inside(args: argparse.Namespace) -> int:
    import can

    try:
        can.Bus(interface="socketcan", channel=CHANNEL, ignore_config=True).shutdown()
    except OSError as exc:
        sys.exit(f"bench_live: error: no SocketCAN {CHANNEL} here ({exc}); run it through tools/with-vcan")
    scale = args.time_scale if args.time_scale is not None else (20.0 if IN_VM else 1.0)
    where = "emulated kernel (tools/vcan_vm.py)" if IN_VM else "native vcan0"
    print(f"inside: {where}, {os.cpu_count()} CPU(s), load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    before = reference_cpu_s(1)[0]
    sys_before = syscall_reference_cpu_s()
    print(
        f"inside: reference (ECU replay of {REFERENCE.name}) before the live run: {before:.2f} s CPU; "
        f"kernel-bound reference {sys_before:.2f} s",
        flush=True,
    )
    with tempfile.TemporaryDirectory(prefix="bench-live-") as tmp:
        live = live_run(Path(args.scenario), scale, Path(tmp))
    show_live(live)
    after = reference_cpu_s(1)[0]
    sys_after = syscall_reference_cpu_s()
    print(f"inside: reference after the live run: {after:.2f} s CPU; kernel-bound reference {sys_after:.2f} s")
    result = {
        "where": where,
        "in_vm": IN_VM,
        "reference_cpu_s": [before, after],
        "syscall_reference_cpu_s": [sys_before, sys_after],
        "live": live,
    }
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return 0


def show_live(live: dict) -> None:
    print(
        f"inside: ECU on {CHANNEL} at --time-scale {live['time_scale']:g} with plant-sim {live['scenario']} "
        f"({live['duration_s']:g} s): {live['ecu_ticks']} ticks, {live['ecu_overruns']} overruns, "
        f"{live['ecu_late_ticks']} late ticks caught up, {live['ecu_frames_received']} frames received; "
        f"plant: {live['plant_deadline_overruns']}"
    )
    if live["window_wall_s"] is None:
        print("inside: no window of samples (the run too short for the sampling?)")
        return
    print(
        f"inside: window ({live['window_from']}, from ECU time {live['window_start_ecu_s']:.2f} s) "
        f"{live['window_wall_s']:.1f} s wall = {live['window_ticks']:.0f} ticks: "
        f"{live['window_cpu_s']:.2f} s CPU (user {live['window_user_s']:.2f}, system {live['window_sys_s']:.2f}) = "
        f"{live['cpu_per_tick_ms']:.3f} ms per tick; "
        f"{live['share_at_scale_pct']:.1f} % of one core at --time-scale {live['time_scale']:g}, "
        f"{live['share_200hz_pct']:.1f} % at 200 Hz real time"
    )
    if "halves_cpu_per_tick_ms" in live:
        first, second = live["halves_cpu_per_tick_ms"]
        print(f"inside: CPU per tick in the first half of the whole window {first:.3f} ms, second half {second:.3f} ms")


# =========================================================================================
# host: native reference, the inside run through tools/with-vcan, the figures
# =========================================================================================
def run_inside(args: argparse.Namespace, tmp: Path) -> tuple[dict | None, str]:
    """Run ``--inside`` through tools/with-vcan, echoing its lines; (its JSON, or None and why not)."""
    out = tmp / "inside.json"
    cmd = [sys.executable, str(WITH_VCAN), "--share-rw", str(tmp), "--timeout", str(args.timeout)]
    cmd += ["--", sys.executable, str(Path(__file__).resolve()), "--inside", "--json", str(out)]
    cmd += ["--scenario", str(args.scenario)]
    if args.time_scale is not None:
        cmd += ["--time-scale", str(args.time_scale)]
    print("live run through tools/with-vcan (in the emulated kernel: minutes, most of it imports over 9p)", flush=True)
    tail: list[str] = []
    with subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) as proc:
        assert proc.stdout is not None
        for line in proc.stdout:
            line = line.replace("\r", "").rstrip("\n")
            print(f"  | {line}", flush=True)
            if line.strip():
                tail = (tail + [line.strip()])[-3:]
        rc = proc.wait()
    if rc == EXIT_NO_VCAN:
        return None, f"not measured: {no_vcan_reason(tail)}"
    if rc != 0 or not out.exists():
        return None, f"not measured: tools/with-vcan exit {rc}: {tail[-1][:120] if tail else 'no output'}"
    return json.loads(out.read_text()), ""


def no_vcan_reason(lines: list[str]) -> str:
    """tools/with-vcan's refusal in short: why there is no vcan0 natively, and why not in the VM."""
    text = next((ln for ln in reversed(lines) if "cannot get" in ln), lines[-1] if lines else "")
    text = text.split(f"cannot get {CHANNEL}: ", 1)[-1].split(". To get", 1)[0]
    native, _, vm = text.rpartition("; and ")
    return (
        f"no {CHANNEL} here ({native.split(';')[0][:80]}), and {vm[:120]}" if native else f"no {CHANNEL}: {text[:160]}"
    )


def figures(native_ref: list[float], native_sys: list[float], res: dict | None, why: str) -> dict:
    """The raw figures of the host's run: native references, the inside's, slowdowns, shares.

    The headline scales the whole CPU time by the replay's slowdown. A second estimate scales
    the user time by it and the system time by the kernel-bound reference's slowdown (the
    emulator may slow the kernel's work otherwise than Python's)."""
    r: dict = {"native_reference_cpu_s": native_ref, "native_reference_s": statistics.median(native_ref)}
    r["native_syscall_reference_cpu_s"] = native_sys
    r["load_host"] = list(os.getloadavg())
    if res is None:
        r["missing"] = why
        return r
    live = res["live"]
    vm_ref = statistics.fmean(res["reference_cpu_s"])
    r.update(where=res["where"], in_vm=res["in_vm"], inside_reference_cpu_s=res["reference_cpu_s"], live=live)
    r["slowdown"] = vm_ref / r["native_reference_s"]
    if live.get("window_wall_s") is None:
        r["missing"] = "not measured: no window of CPU samples in the live run"
        return r
    r["native_share_pct"] = live["share_200hz_pct"] / r["slowdown"]
    r["native_cpu_per_tick_ms"] = live["cpu_per_tick_ms"] / r["slowdown"]
    sys_ref = res.get("syscall_reference_cpu_s")
    if sys_ref:
        r["syscall_slowdown"] = statistics.fmean(sys_ref) / statistics.median(native_sys)
        per_tick = (live["window_user_s"] / r["slowdown"] + live["window_sys_s"] / r["syscall_slowdown"]) / live[
            "window_ticks"
        ]
        r["native_share_split_pct"] = 100.0 * per_tick / DT
    return r


def rows(r: dict) -> tuple[list[dict], list[dict]]:
    """Table rows and checks for tools/bench_all.py."""
    table: list[dict] = []
    checks: list[dict] = []
    live = r.get("live")
    if live is not None and live.get("window_wall_s") is not None:
        where = "in the emulated kernel" if r["in_vm"] else "on native vcan0"
        table.append(
            {
                "figure": f"live ECU CPU share of one core at 200 Hz, {where} (measured)",
                "unit": "%",
                "ours": live["share_200hz_pct"],
                "peer": None,
                "ratio": None,
                "target": "—",
                "met": None,
                "note": f"{live['window_ticks']:.0f} ticks at --time-scale {live['time_scale']:g}, "
                f"{live['ecu_overruns']} overruns; emulator slowdown {r['slowdown']:.1f}x"
                + (
                    "; ms per tick in its halves {:.1f}, {:.1f} (window: {})".format(
                        *live["halves_cpu_per_tick_ms"], live["window_from"]
                    )
                    if "halves_cpu_per_tick_ms" in live
                    else ""
                ),
            }
        )
    if "native_share_pct" not in r:
        table.append(
            {
                "figure": FIGURE,
                "unit": "%",
                "ours": None,
                "peer": None,
                "ratio": None,
                "target": f"<= {TARGET_PCT:g} %",
                "met": None,
                "peer_missing": r.get("missing", "not measured"),
            }
        )
        return table, checks
    share = r["native_share_pct"]
    table.append(
        {
            "figure": FIGURE,
            "unit": "%",
            "ours": share,
            "peer": None,
            "ratio": TARGET_PCT / share if share > 0 else None,
            "target": f"<= {TARGET_PCT:g} %",
            "met": share <= TARGET_PCT,
            "note": f"ratio: target / figure; measured {live['share_200hz_pct']:.1f} % / slowdown {r['slowdown']:.1f}x"
            + (
                f"; user and system time scaled apart: {r['native_share_split_pct']:.2f} %"
                if "native_share_split_pct" in r
                else ""
            ),
        }
    )
    received = live.get("ecu_frames_received") or 0
    checks.append(
        {
            "check": "live ECU ticked on the plant's frames",
            "value": f"{live['ecu_ticks']} ticks, {received} frames received",
            "ok": bool(live["ecu_ticks"]) and received > 0,
        }
    )
    return table, checks


def host(args: argparse.Namespace) -> int:
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"host: {os.cpu_count()} CPU(s), load average {load}")
    native = reference_cpu_s(args.repeat)
    native_sys = [syscall_reference_cpu_s() for _ in range(args.repeat)]
    print(
        f"host: reference (ECU replay of {REFERENCE.name}) natively: "
        f"{', '.join(f'{t:.3f}' for t in native)} s CPU (median {statistics.median(native):.3f} s); "
        f"kernel-bound reference {statistics.median(native_sys):.3f} s",
        flush=True,
    )
    with tempfile.TemporaryDirectory(prefix="bench-live-") as tmp:
        res, why = run_inside(args, Path(tmp))
    if res is not None:  # the host's load moves while the VM runs: the native reference again, after it
        native += reference_cpu_s(args.repeat)
        native_sys += [syscall_reference_cpu_s() for _ in range(args.repeat)]
        print(
            f"host: reference natively after the VM: {', '.join(f'{t:.3f}' for t in native[args.repeat :])} s CPU; "
            f"median of all {statistics.median(native):.3f} s",
            flush=True,
        )
    r = figures(native, native_sys, res, why)
    if "native_share_pct" in r:
        live = r["live"]
        print(
            f"where    : {r['where']}; reference {', '.join(f'{t:.2f}' for t in r['inside_reference_cpu_s'])} s CPU "
            f"there (before, after) vs {r['native_reference_s']:.3f} s natively: slowdown {r['slowdown']:.1f}x"
        )
        print(
            f"measured : {live['share_200hz_pct']:.1f} % of one core at 200 Hz ({live['cpu_per_tick_ms']:.3f} ms CPU "
            f"per 5 ms tick, over {live['window_ticks']:.0f} ticks at --time-scale {live['time_scale']:g}: "
            f"{live['share_at_scale_pct']:.1f} % of a core at that pace; {live['ecu_overruns']} overruns)"
        )
        print(
            f"native   : {r['native_share_pct']:.2f} % of one core at 200 Hz ({r['native_cpu_per_tick_ms']:.4f} ms per "
            f"tick; target <= {TARGET_PCT:g} %: {'met' if r['native_share_pct'] <= TARGET_PCT else 'NOT met'})"
        )
        if "native_share_split_pct" in r:
            print(
                f"split    : user time / {r['slowdown']:.1f}x + system time ({live['window_sys_s']:.2f} of "
                f"{live['window_cpu_s']:.2f} s) / the kernel-bound reference's {r['syscall_slowdown']:.1f}x: "
                f"{r['native_share_split_pct']:.2f} % (a second estimate)"
            )
    else:
        print(f"live ECU CPU share: {r['missing']}")
    if args.json:
        table, checks = rows(r)
        args.json.write_text(json.dumps({"bench": "live", "rows": table, "checks": checks, "raw": r}, indent=1))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", type=Path, default=SCENARIO, help=f"the plant's scenario (default {SCENARIO.name})")
    ap.add_argument("--quick", action="store_true", help="1 native reference run before the VM and 1 after")
    ap.add_argument(
        "--time-scale",
        type=float,
        metavar="X",
        help="plant and ECU X times slower than real time (default: 20 in the emulated kernel, 1 natively)",
    )
    ap.add_argument("--repeat", type=int, default=3, metavar="N", help="native reference runs (default 3; median)")
    ap.add_argument("--timeout", type=float, default=1500.0, metavar="S", help="tools/with-vcan --timeout")
    ap.add_argument("--json", type=Path, metavar="PATH", help="also write the figures as JSON to PATH")
    ap.add_argument("--inside", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.time_scale is not None and not args.time_scale > 0:
        ap.error(f"--time-scale: expected a positive number, got {args.time_scale}")
    if args.repeat < 1:
        ap.error(f"--repeat: expected at least 1, got {args.repeat}")
    if args.quick:
        args.repeat = 1
    return inside(args) if args.inside else host(args)


if __name__ == "__main__":
    sys.exit(main())
