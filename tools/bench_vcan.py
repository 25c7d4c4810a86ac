"""Frames per second on a real SocketCAN ``vcan0``: python-can against can-utils.

Run it where vcan0 exists, or through the emulated kernel::

    tools/with-vcan .venv/bin/python tools/bench_vcan.py [--frames N]

Prints, for N 8-byte frames:

* ``cangen`` (can-utils, C) sending as fast as it can, ``candump`` counting: the kernel's
  and the machine's ceiling, the peer;
* python-can ``bus.send`` sending, ``candump`` counting: what the plant can emit;
* ``cangen`` sending, python-can ``bus.recv`` receiving: what the ECU's receive thread can
  take;

each with its ratio to the peer, and the share of a full 500 kbit/s and 1 Mbit/s bus
(an 8-byte standard frame is about 111 bits with stuffing: 4,500 and 9,000 frames/s).
Nothing is asserted; the figures vary with the machine's load.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time

import can

CHANNEL = "vcan0"
BUS_500K, BUS_1M = 4500.0, 9000.0  # 8-byte standard frames per second, with bit stuffing


def _candump_count(n: int, start_sender) -> tuple[float, int]:
    """Frames/s and count seen by ``candump`` while ``start_sender()`` sends ``n`` frames."""
    dump = subprocess.Popen(["candump", "-n", str(n), CHANNEL], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    time.sleep(0.5)  # candump has bound its socket
    t0 = time.perf_counter()
    start_sender()
    seen = sum(1 for _ in dump.stdout)
    dt = time.perf_counter() - t0
    dump.wait()
    return seen / dt, seen


def bench(n: int) -> None:
    for tool in ("cangen", "candump"):
        if shutil.which(tool) is None:
            sys.exit(f"bench_vcan: error: {tool} not found (apt install can-utils)")
    try:
        bus = can.Bus(interface="socketcan", channel=CHANNEL, ignore_config=True)
    except OSError as exc:
        sys.exit(f"bench_vcan: error: no SocketCAN {CHANNEL} here ({exc}); run it through tools/with-vcan")

    def cangen() -> None:
        # -g 0: no gap; -L 8 -D i: 8 data bytes; -I 123: one id; -n: this many; -p 1: poll on ENOBUFS
        subprocess.run(["cangen", CHANNEL, "-g", "0", "-L", "8", "-D", "i", "-I", "123", "-n", str(n), "-p", "1"], check=True)

    peer, _ = _candump_count(n, cangen)

    msg = can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False)

    def pysend() -> None:
        for _ in range(n):
            while True:
                try:
                    bus.send(msg)
                    break
                except can.CanOperationError:  # ENOBUFS: let the queue drain
                    time.sleep(0.0005)

    ours_tx, _ = _candump_count(n, pysend)

    gen = subprocess.Popen(["cangen", CHANNEL, "-g", "0", "-L", "8", "-D", "i", "-I", "123", "-n", str(n), "-p", "1"])
    t0 = time.perf_counter()
    got = 0
    while got < n and bus.recv(timeout=2.0) is not None:
        got += 1
    ours_rx = got / (time.perf_counter() - t0)
    gen.wait()
    bus.shutdown()

    where = "emulated kernel (tools/vcan_vm.py)" if os.environ.get("FDI_VCAN_VM") == "1" else "native"
    print(f"vcan0, {where}, {n} frames of 8 bytes")
    print(f"  cangen -> candump (peer)      {peer:10,.0f} frames/s")
    print(f"  python-can send -> candump    {ours_tx:10,.0f} frames/s  ({ours_tx / peer:.2f}x the peer)")
    print(f"  cangen -> python-can recv     {ours_rx:10,.0f} frames/s  ({ours_rx / peer:.2f}x the peer; {got} of {n} received)")
    for name, rate in (("python-can send", ours_tx), ("python-can recv", ours_rx)):
        print(f"  {name}: {rate / BUS_500K:.2f}x a full 500 kbit/s bus, {rate / BUS_1M:.2f}x a full 1 Mbit/s bus")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_vcan", description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=20000, metavar="N", help="frames per measurement (default 20000)")
    args = p.parse_args(argv)
    if args.frames <= 0:
        p.error(f"--frames: expected a positive number, got {args.frames}")
    bench(args.frames)
    return 0


if __name__ == "__main__":
    sys.exit(main())
