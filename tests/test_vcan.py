"""Real Linux SocketCAN: our frames over ``vcan0``, and the tool that gives us one.

The ``vcan`` tests run on a real kernel CAN stack: natively where ``vcan0`` exists, else
inside the emulated kernel of ``tools/vcan_vm.py`` (see ``tests/vcan_gate.py``), else they
are skipped with how to enable them. Python in the emulated kernel is about 8x slower,
so they are short (a 256-frame burst, a 0.5 s scenario).

The other tests check the VM tool's parts against independent readers (``cpio``) and
known kernel facts, and run one VM command end to end where the VM is available.
"""

from __future__ import annotations

import gzip
import math
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

from ecu_fdi.dbc import cycle_time_s, default_database
from ecu_fdi.e2e import E2EStatus, Protector, check, counter_of, e2e_spec
from ecu_fdi.logio import read_candump
from ecu_fdi.tick import SENSOR_NODES

import vcan_gate

CHANNEL = vcan_gate.CHANNEL
FILES = Path(__file__).resolve().parent / "files"
SCENARIO = FILES / "vcan_short.toml"
SCENARIO_DURATION_S = 0.5  # duration_s of vcan_short.toml
PROBE_ID = 0x7F0  # not in the DBC: marks the start and end of a candump recording

vm = vcan_gate.load_vm_tool()


def open_socketcan() -> can.BusABC:
    return can.Bus(interface="socketcan", channel=CHANNEL, ignore_config=True)


# =========================================================================================
# on vcan0
# =========================================================================================
@pytest.mark.vcan
def test_protected_burst_crosses_vcan0_bit_exact_and_in_order():
    """256 E2E-protected CORNER_FL frames, sent in bursts of 32, arrive on a second socket.

    SocketCAN delivers a frame to every other CAN_RAW socket on the interface (local
    loopback) but not back to its sender (CAN_RAW_RECV_OWN_MSGS is off by default). Each
    burst is read before the next is sent, well within the socket receive buffer.
    """
    db = default_database()
    protector = Protector(db, "CORNER_FL")
    message = protector.message
    spec = e2e_spec(db, message)
    rng = np.random.default_rng(1107)  # fixed seed: reproducible signal values
    signals = [message.get_signal_by_name(n) for n in ("SpringForce_FL", "WheelSpeedZ_FL")]
    rx, tx = open_socketcan(), open_socketcan()
    try:
        rx.set_filters([{"can_id": message.frame_id, "can_mask": 0x7FF, "extended": False}])
        last_counter = None
        last_ts = 0.0
        received = 0
        for _burst in range(8):
            sent = []
            for _ in range(32):
                values = {s.name: float(rng.uniform(s.minimum, s.maximum)) for s in signals}
                data = protector.encode(values)
                tx.send(can.Message(arbitration_id=message.frame_id, data=data, is_extended_id=False))
                sent.append((values, data))
            for values, data in sent:
                msg = rx.recv(timeout=5.0)
                assert msg is not None, f"frame {received} of the burst did not arrive on {CHANNEL}"
                assert (msg.arbitration_id, msg.is_extended_id, bytes(msg.data)) == (message.frame_id, False, data)
                status = check(spec, msg.data, last_counter)
                assert status is E2EStatus.OK, f"frame {received}: E2E {status}"
                last_counter = counter_of(msg.data)
                decoded = message.decode(bytes(msg.data), decode_choices=False)
                for s in signals:  # the DBC scaling loses at most one LSB
                    assert abs(decoded[s.name] - values[s.name]) <= s.scale, s.name
                assert msg.timestamp >= last_ts and msg.timestamp > 1e9  # kernel epoch timestamps
                last_ts = msg.timestamp
                received += 1
        assert rx.recv(timeout=0.2) is None, "more frames than were sent"
        assert tx.recv(timeout=0.0) is None, "the sender received its own frames"
        assert received == 256
    finally:
        rx.shutdown()
        tx.shutdown()


def _wait_for_probe(path: Path, payload: bytes, proc: subprocess.Popen, timeout: float = 30.0) -> None:
    """Send probe frames until candump has written one with ``payload`` (it is recording)."""
    needle = f"{PROBE_ID:03X}#{payload.hex().upper()}"
    bus = open_socketcan()
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            assert proc.poll() is None, f"candump exited with {proc.returncode}: {proc.stderr.read()!r}"
            bus.send(can.Message(arbitration_id=PROBE_ID, data=payload, is_extended_id=False))
            time.sleep(0.1)
            if needle in path.read_text(encoding="ascii", errors="replace"):
                return
        pytest.fail(f"candump -L {CHANNEL} wrote no probe frame within {timeout:g} s")
    finally:
        bus.shutdown()


@pytest.mark.vcan
def test_plant_sim_on_vcan0_recorded_by_candump(tmp_path, capsys):
    """``plant-sim run`` on socketcan/vcan0 while ``candump -L`` records the bus.

    Evidence: the recording holds exactly the frames plant-sim logged as sent, in order and
    bit-exact; every sensor frame passes its E2E check with consecutive counters; every
    sensor message of the DBC is there at least once per cycle time of the run.
    """
    from plant_sim.cli import main as plant_sim_main  # the `plant-sim` console script's entry point

    candump = shutil.which("candump")
    if candump is None:
        pytest.skip("candump not found: apt-get install can-utils")
    recorded, plant_log = tmp_path / "candump.log", tmp_path / "plant.log"
    with open(recorded, "wb") as fh:
        dump = subprocess.Popen([candump, "-L", CHANNEL], stdout=fh, stderr=subprocess.PIPE)
    try:
        _wait_for_probe(recorded, b"start", dump)
        # the console script's entry point, in this process: a second Python would pay its
        # imports again, and they take seconds in the emulated kernel
        argv = ["run", str(SCENARIO), "--interface", "socketcan", "--channel", CHANNEL, "--log", str(plant_log),
                "--no-realtime"]
        code = plant_sim_main(argv)
        out, err = capsys.readouterr()
        assert code == 0, f"plant-sim {' '.join(argv)} exited {code}\n{out}\n{err}"
        assert f"on socketcan:{CHANNEL}" in out
        _wait_for_probe(recorded, b"end", dump)
    finally:
        dump.send_signal(signal.SIGINT)
        try:
            dump.wait(timeout=10)
        except subprocess.TimeoutExpired:
            dump.kill()
            dump.wait()
        dump.stderr.close()

    frames = [f for f in read_candump(recorded) if f.arbitration_id != PROBE_ID]
    sent = list(read_candump(plant_log))
    assert frames, "candump recorded no frame of plant-sim"
    assert all(f.channel == CHANNEL for f in frames)
    assert [(f.arbitration_id, f.data) for f in frames] == [(f.arbitration_id, f.data) for f in sent]
    assert all(b.timestamp >= a.timestamp for a, b in zip(frames, frames[1:]))  # kernel receive order

    db = default_database()
    sensor_messages = {m.frame_id: m for m in db.messages if set(m.senders) & set(SENSOR_NODES)}
    specs = {fid: e2e_spec(db, m) for fid, m in sensor_messages.items()}
    last: dict[int, int | None] = dict.fromkeys(sensor_messages)
    counts: dict[int, int] = dict.fromkeys(sensor_messages, 0)
    for i, frame in enumerate(frames):
        if frame.arbitration_id not in sensor_messages:
            continue
        spec = specs[frame.arbitration_id]
        assert spec is not None and len(frame.data) == spec.length, f"frame {i}: 0x{frame.arbitration_id:X}"
        status = check(spec, frame.data, last[frame.arbitration_id])
        assert status is E2EStatus.OK, f"frame {i} ({spec.name}): E2E {status}"
        last[frame.arbitration_id] = counter_of(frame.data)
        counts[frame.arbitration_id] += 1
    for fid, message in sensor_messages.items():
        cycle = cycle_time_s(message)
        assert cycle is not None, message.name
        assert counts[fid] >= math.floor(SCENARIO_DURATION_S / cycle + 1e-9), (message.name, counts[fid])


# =========================================================================================
# the tool and the gate (no CAN needed)
# =========================================================================================
def test_gate_decision_follows_what_the_machine_has():
    hint = "HINT"
    assert vcan_gate.decide((True, "ok"), False, "no qemu", hint).mode == "native"
    assert vcan_gate.decide((True, "ok"), True, None, hint).mode == "native"  # the guest itself
    assert vcan_gate.decide((False, "no AF_CAN"), False, None, hint).mode == "vm"
    broken = vcan_gate.decide((False, "no vcan0"), True, None, hint)
    assert broken.mode == "broken" and "no vcan0" in broken.reason  # never a nested VM
    skip = vcan_gate.decide((False, "errno 97"), False, "qemu-system-x86_64 not found", hint)
    assert skip.mode == "skip" and skip.reason.startswith(hint) and "qemu" in skip.reason
    real_hint = vcan_gate.enable_hint(vm)
    assert "tools/vcan_vm.py prepare" in real_hint and "ip link add dev vcan0 type vcan" in real_hint


def test_load_order_puts_every_dependency_first():
    # the depends= of the Debian 6.1 modules (read with modinfo from linux-image-6.1.0-58-amd64)
    deps = {
        "virtio_ring": [], "virtio": ["virtio_ring"], "virtio_pci_legacy_dev": [], "virtio_pci_modern_dev": [],
        "virtio_pci": ["virtio_ring", "virtio_pci_modern_dev", "virtio_pci_legacy_dev", "virtio"],
        "netfs": [], "fscache": ["netfs"], "9pnet": [], "9pnet_virtio": ["virtio", "9pnet", "virtio_ring"],
        "9p": ["9pnet", "fscache", "netfs"], "can": [], "can-raw": ["can"], "can-dev": [], "vcan": ["can-dev"],
    }
    assert vm.resolve_load_order(vm.INSMOD_ORDER, deps.__getitem__) == list(vm.INSMOD_ORDER)
    shuffled = list(deps)
    random.Random(5).shuffle(shuffled)  # seeded
    order = vm.resolve_load_order(shuffled, deps.__getitem__)
    assert sorted(order) == sorted(deps)
    for name in order:
        assert all(order.index(d) < order.index(name) for d in deps[name]), name
    with pytest.raises(vm.VmError, match="cycle"):
        vm.resolve_load_order(["a"], {"a": ["b"], "b": ["a"]}.__getitem__)


@pytest.mark.skipif(shutil.which("cpio") is None, reason="cpio not found: apt-get install cpio")
def test_initramfs_is_a_newc_archive_that_cpio_reads(tmp_path):
    modules = [("virtio_ring", b"\x7fELF ring"), ("can-raw", b"\x7fELF raw" * 3)]
    image = vm.build_initramfs(b"BUSYBOX" * 5, modules, init="#!/bin/busybox sh\necho hi\n")
    listing = subprocess.run(["cpio", "-itv", "--quiet"], input=gzip.decompress(image), capture_output=True, check=True)
    lines = listing.stdout.decode().splitlines()
    by_name = {line.split()[-1]: line for line in lines}
    assert by_name["init"].startswith("-rwxr-xr-x")
    assert by_name["bin/busybox"].startswith("-rwxr-xr-x")
    assert by_name["dev/console"].startswith("c") and "5,   1" in by_name["dev/console"]
    assert by_name["lib/modules"].startswith("d")
    dest = tmp_path / "root"
    dest.mkdir()
    subprocess.run(["cpio", "-id", "--quiet", "--no-absolute-filenames", "--nonmatching", "dev/console"],
                   input=gzip.decompress(image), cwd=dest, check=True)
    assert (dest / "lib/modules/can-raw.ko").read_bytes() == b"\x7fELF raw" * 3
    assert (dest / "lib/modules/order").read_text() == "virtio_ring\ncan-raw\n"
    assert (dest / "init").read_text() == "#!/bin/busybox sh\necho hi\n"
    assert vm.build_initramfs(b"BUSYBOX" * 5, modules) == vm.build_initramfs(b"BUSYBOX" * 5, modules)  # reproducible


def test_console_splitter_keeps_the_command_bytes_whatever_the_chunking():
    token = "0123abcd"
    body = b"line one\n\x1b[1mprogress\r50%\rdone\n@@vcan-vm:not-the-token:end:3@@\nno newline at end"
    console = b"SeaBIOS...\n[ 1.0] boot noise\n@@vcan-vm:" + token.encode() + b":begin@@\n" + body
    console += b"@@vcan-vm:" + token.encode() + b":end:42@@\n[ 9.9] reboot: Power down\n"
    rng = random.Random(31)  # seeded chunking
    for _ in range(200):
        out = bytearray()
        splitter = vm._ConsoleSplitter(token, out.extend)
        i = 0
        while i < len(console):
            n = rng.randint(1, 40)
            splitter.feed(console[i:i + n])
            i += n
        assert bytes(out) == body
        assert splitter.end_code == 42 and splitter.state == "done"


def _tool(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(vcan_gate.VM_TOOL), *args], capture_output=True, text=True,
                          env=env, timeout=120)


def test_cli_help_and_errors_say_how_to_fix(tmp_path):
    helped = _tool("--help")
    assert helped.returncode == 0 and "vcan0" in helped.stdout and "prepare" in helped.stdout
    missing = _tool("run", "--dir", str(tmp_path), "--", "true")
    assert missing.returncode == 2
    assert missing.stderr.startswith("error: ") and "Traceback" not in missing.stderr
    assert "prepare" in missing.stderr or "apt-get install" in missing.stderr
    no_qemu = _tool("run", "--", "true", env={**os.environ, "PATH": str(tmp_path)})
    assert no_qemu.returncode == 2 and no_qemu.stderr.startswith("error: qemu-system-x86_64 not found")
    status = _tool("status", "--dir", str(tmp_path))
    assert status.returncode == 0 and "vcan tests:" in status.stdout and "not prepared" in status.stdout


@pytest.mark.skipif(vm.vm_unavailable() is not None or os.environ.get(vm.MARKER_ENV) == "1",
                    reason="the vcan VM is not prepared here (python3 tools/vcan_vm.py prepare), or this is the VM")
def test_vm_runs_a_command_with_vcan0_and_returns_its_exit_code(tmp_path):
    """One VM run end to end: output streamed, exit code kept, writable share, marker, vcan0."""
    script = ('cat /sys/class/net/vcan0/type > "$1/type"; echo "$FDI_VCAN_VM" > "$1/marker"; pwd > "$1/cwd"; '
              'printf "to stdout\\n"; echo "to stderr" >&2; exit 7')
    result = vm.run(["sh", "-c", script, "sh", str(tmp_path)], cwd=vm.PROJECT_ROOT, writable=[tmp_path], timeout=300)
    assert result.failure is None, f"{result.failure}\n{result.console_tail()}"
    assert result.returncode == 7
    assert result.output == b"to stdout\nto stderr\n"
    assert (tmp_path / "type").read_text().strip() == "280"  # ARPHRD_CAN: a CAN interface
    assert (tmp_path / "marker").read_text().strip() == "1"
    assert (tmp_path / "cwd").read_text().strip() == str(vm.PROJECT_ROOT)
    assert result.boot_s is not None and result.command_s is not None
