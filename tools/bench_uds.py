#!/usr/bin/env python3
"""P2 of the UDS server: how long a tester waits for an answer, against the 50 ms it announces.

The ECU runs live at 200 Hz (``LiveEcu`` with ``LiveServices``). A client sends requests
back to back and times each one from the send to the answer (wall time, on the client's
side). The requests are ``22 F1 95`` (a 19-byte answer, multi-frame), ``19 02 FF`` (every
DTC, multi-frame) and ``3E 00`` (single frame). The time includes the wait for the next
tick (0 to 5 ms, by design: the server answers between ticks), the server's work, and the
ISO-TP transport on both sides. The figures:

* ``--transport python``: can-isotp's user-space stacks on a virtual bus, in this process;
* ``--transport kernel``: the kernel's ISO-TP sockets on vcan0. On these machines vcan0
  exists only in the emulated kernel (``tools/with-vcan``), where Python runs several
  times slower. That slowdown is measured here: the same CPU-bound reference workload is
  timed on the host and in the guest. The guest's times are then divided by it, to give an
  estimate for a native kernel. Both the measured and the scaled figures are printed. The scaling keeps the mean
  wait for the next tick (2.5 ms: the emulator does not stretch a sleep) and divides the
  rest by the slowdown.

``python tools/bench_uds.py`` runs the python transport here, then itself in the emulated
kernel (``--transport kernel --json``) where qemu and the prepared VM are, and prints both.
Nothing is asserted: this measures the machine (tests assert bytes, not time).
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

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
sys.path.insert(0, str(ROOT))

P2_TARGET_MS = 50.0
REQUESTS = ("22 F1 95", "19 02 FF", "3E 00")


def reference_workload() -> float:
    """Seconds for a fixed CPU-bound mix (Python loops, small numpy, struct): the slowdown's yardstick."""
    import struct

    import numpy as np

    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        acc = 0
        for i in range(300_000):
            acc += i * i % 7
        a = np.arange(64.0)
        for _ in range(3_000):
            a = np.sqrt(a * a + 1.0)
        for i in range(50_000):
            struct.pack(">HHf", i & 0xFFFF, 7, 1.5)
        best = min(best, time.perf_counter() - t0)
    return best


def measure(transport: str, n: int, channel: str | None) -> dict:
    import uds_conformance as uc

    with tempfile.TemporaryDirectory() as tmp:
        with uc.live_ecu(transport, Path(tmp), channel) as (live, ch):
            server = live.services[0].server
            with uc.uds_client(transport, ch, timeout=5.0) as client:
                conn = client.conn
                times: dict[str, list[float]] = {r: [] for r in REQUESTS}
                for k in range(n):
                    req = REQUESTS[k % len(REQUESTS)]
                    payload = bytes.fromhex(req.replace(" ", ""))
                    conn.empty_rxqueue()
                    t0 = time.perf_counter()
                    conn.send(payload)
                    answer = conn.wait_frame(timeout=5.0, exception=False)
                    t1 = time.perf_counter()
                    if answer is None or answer[0] != payload[0] + 0x40:
                        raise SystemExit(f"bench_uds: no or wrong answer to {req}: {answer!r}")
                    times[req].append((t1 - t0) * 1e3)
            handling = [x * 1e3 for x in server.latencies]
            ticks, overruns = live.ticks, live.overruns
    every = [x for v in times.values() for x in v]
    return {
        "transport": transport,
        "requests": len(every),
        "per_request_ms": {r: _stats(v) for r, v in times.items()},
        "all_ms": _stats(every),
        "server_handling_ms": _stats(handling),
        "ticks": ticks,
        "overruns": overruns,
        "reference_s": reference_workload(),
        "in_vm": os.environ.get("FDI_VCAN_VM") == "1",
    }


def _stats(v: list[float]) -> dict:
    if not v:
        return {}
    s = sorted(v)
    return {
        "median": statistics.median(s),
        "p95": s[min(len(s) - 1, int(0.95 * len(s)))],
        "max": s[-1],
        "n": len(s),
    }


#: mean wait for the next tick (half the 5 ms period): wall time the emulator does not stretch
TICK_WAIT_MS = 2.5


def _scaled(x: float, scale: float, wait: float) -> float:
    """A guest time as a native estimate: the tick wait as it is, the rest divided by the slowdown."""
    return x if scale == 1.0 else max(0.0, x - wait) / scale + wait


def _row(name: str, st: dict, scale: float = 1.0, wait: float = TICK_WAIT_MS) -> str:
    m, p, x = (_scaled(st[k], scale, wait) for k in ("median", "p95", "max"))
    return f"  {name:<22} median {m:7.2f} ms   p95 {p:7.2f} ms   max {x:7.2f} ms   (n {st['n']})"


def report(res: dict, scale: float = 1.0, label: str = "") -> None:
    print(
        f"{res['transport']} transport{label}: {res['requests']} requests, {res['ticks']} ticks, "
        f"{res['overruns']} overruns"
    )
    for req, st in res["per_request_ms"].items():
        print(_row(req, st, scale))
    print(_row("all", res["all_ms"], scale))
    print(_row("server handling", res["server_handling_ms"], scale, wait=0.0))
    p95 = _scaled(res["all_ms"]["p95"], scale, TICK_WAIT_MS)
    verdict = "met" if p95 <= P2_TARGET_MS else "NOT met"
    print(f"  P2 <= {P2_TARGET_MS:g} ms at p95: {p95:.2f} ms, {verdict}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--transport", choices=("python", "kernel", "both"), default="both")
    p.add_argument("--requests", type=int, default=300, help="requests per run (default: %(default)s)")
    p.add_argument("--channel", help="bus channel (kernel: vcan0)")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON line (the VM's half)")
    args = p.parse_args(argv)
    if args.transport in ("python", "kernel"):
        res = measure(args.transport, args.requests, args.channel)
        if args.json:
            print("BENCH_UDS " + json.dumps(res))
        else:
            report(res)
        return 0
    native = measure("python", args.requests, None)
    report(native)
    print(f"  reference workload here: {native['reference_s'] * 1e3:.1f} ms")
    cmd = [
        str(ROOT / "tools" / "with-vcan"),
        "--",
        sys.executable,
        __file__,
        "--transport",
        "kernel",
        "--requests",
        str(args.requests),
        "--json",
    ]
    print("kernel transport: running in vcan0 (tools/with-vcan) ...", flush=True)
    proc = subprocess.run(cmd, capture_output=True, text=True)
    line = next((x for x in proc.stdout.splitlines() if x.startswith("BENCH_UDS ")), None)
    if line is None:
        print(f"kernel transport: not measured (tools/with-vcan exit {proc.returncode}):\n{proc.stdout[-2000:]}")
        return 0
    vm = json.loads(line.removeprefix("BENCH_UDS "))
    slowdown = vm["reference_s"] / native["reference_s"] if vm["in_vm"] else 1.0
    where = "in the emulated kernel" if vm["in_vm"] else "natively"
    report(vm, label=f", measured {where}")
    if vm["in_vm"]:
        print(
            f"  emulator slowdown (reference workload {vm['reference_s'] * 1e3:.1f} ms there / "
            f"{native['reference_s'] * 1e3:.1f} ms here): {slowdown:.1f}x"
        )
        report(vm, scale=slowdown, label=", scaled to native by that slowdown")
    return 0


if __name__ == "__main__":
    sys.exit(main())
