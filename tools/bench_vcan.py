"""Frames per second on a real SocketCAN ``vcan0``: python-can against can-utils.

Run it where vcan0 exists, or through the emulated kernel::

    tools/with-vcan .venv/bin/python tools/bench_vcan.py [--frames N]

Prints, for N 8-byte frames:

* ``cangen`` (can-utils, C) sending as fast as it can, ``candump`` recording: the
  machine's ceiling, the peer;
* python-can ``bus.send`` sending, ``candump`` recording: what the plant can emit;
* ``cangen`` flooding, python-can ``bus.recv`` receiving: what the ECU's receive thread
  can take (frames it could not take are dropped by the kernel);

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
import tempfile
import time

import can

CHANNEL = "vcan0"
BUS_500K, BUS_1M = 4500.0, 9000.0  # 8-byte standard frames per second, with bit stuffing


def _candump_count(start_sender) -> tuple[float, int]:
    """(sender's frames/s, frames candump recorded) while ``start_sender()`` sends.

    candump writes to a file (a pipe read by Python would be the bottleneck). A receiver
    that cannot keep up loses frames when its socket buffer overflows: that shows in the
    count, not in the sender's rate.
    """
    with tempfile.TemporaryFile("w+") as out:
        dump = subprocess.Popen(["candump", "-L", CHANNEL], stdout=out, stderr=subprocess.DEVNULL)
        time.sleep(0.5)  # candump has bound its socket
        t0 = time.perf_counter()
        start_sender()
        dt = time.perf_counter() - t0
        time.sleep(1.0)  # the last frames reach candump
        dump.terminate()
        dump.wait()
        out.seek(0)
        seen = sum(1 for _ in out)
    return N_SENT[0] / dt, seen


N_SENT = [0]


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

    N_SENT[0] = n
    peer, peer_seen = _candump_count(cangen)

    msg = can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False)

    def pysend() -> None:
        for _ in range(n):
            while True:
                try:
                    bus.send(msg)
                    break
                except can.CanOperationError:  # ENOBUFS: let the queue drain
                    time.sleep(0.0005)

    ours_tx, tx_seen = _candump_count(pysend)

    gen = subprocess.Popen(["cangen", CHANNEL, "-g", "0", "-L", "8", "-D", "i", "-I", "123", "-n", str(n), "-p", "1"])
    t0 = time.perf_counter()
    got = 0
    t_last = t0
    while got < n and bus.recv(timeout=1.0) is not None:
        got += 1
        t_last = time.perf_counter()
    gen.wait()
    ours_rx = got / (t_last - t0) if got else 0.0  # up to the last frame received, not the timeout after it
    bus.shutdown()

    where = "emulated kernel (tools/vcan_vm.py)" if os.environ.get("FDI_VCAN_VM") == "1" else "native"
    print(f"vcan0, {where}, {n} frames of 8 bytes")
    print(f"  cangen sends (peer)            {peer:10,.0f} frames/s  (candump recorded {peer_seen} of {n})")
    print(f"  python-can bus.send            {ours_tx:10,.0f} frames/s  ({ours_tx / peer:.2f}x the peer; candump recorded {tx_seen} of {n})")
    print(f"  python-can bus.recv of cangen  {ours_rx:10,.0f} frames/s  ({ours_rx / peer:.2f}x the peer; {got} of {n} received)")
    for name, rate in (("python-can send", ours_tx), ("python-can recv", ours_rx)):
        print(f"  {name}: {rate / BUS_500K:.2f}x a full 500 kbit/s bus, {rate / BUS_1M:.2f}x a full 1 Mbit/s bus")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_vcan", description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=10000, metavar="N", help="frames per measurement (default 20000)")
    args = p.parse_args(argv)
    if args.frames <= 0:
        p.error(f"--frames: expected a positive number, got {args.frames}")
    bench(args.frames)
    return 0


if __name__ == "__main__":
    sys.exit(main())
