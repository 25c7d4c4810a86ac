"""Real Linux SocketCAN: our frames over ``vcan0``, and the tool that gives us one.

The ``vcan`` tests run on a real kernel CAN stack: natively where ``vcan0`` exists, else
inside the emulated kernel of ``tools/vcan_vm.py`` (see ``tests/vcan_gate.py``), else they
are skipped with how to enable them. Python in the emulated kernel is 10-30x slower,
so they are short (a 256-frame burst, a 0.5 s scenario).

The other tests check the VM tool's parts against independent readers (``cpio``) and
known kernel facts, the mode choice of ``tools/with-vcan`` with injected probes (nothing
on the system is changed), and run one command end to end through ``tools/with-vcan`` and
the VM where the VM is available.
"""

from __future__ import annotations

import contextlib
import gzip
import importlib.machinery
import importlib.util
import json
import math
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import types
from pathlib import Path

import can
import numpy as np
import pytest
import vcan_gate

from ecu_fdi.contract.dbc import cycle_time_s, default_database
from ecu_fdi.contract.e2e import E2EStatus, Protector, check, counter_of, e2e_spec
from ecu_fdi.contract.logio import read_candump
from ecu_fdi.contract.names import SENSOR_NODES

CHANNEL = vcan_gate.CHANNEL
FILES = Path(__file__).resolve().parent / "files"
SCENARIO = FILES / "vcan_short.toml"
SCENARIO_DURATION_S = 0.5  # duration_s of vcan_short.toml
PROBE_ID = 0x7F0  # not in the DBC: marks the start and end of a candump recording

vm = vcan_gate.load_vm_tool()
WITH_VCAN = vcan_gate.ROOT / "tools" / "with-vcan"


def _load_with_vcan():
    """``tools/with-vcan`` as a module (a script without ``.py``: its loader is named explicitly)."""
    loader = importlib.machinery.SourceFileLoader("with_vcan", str(WITH_VCAN))
    spec = importlib.util.spec_from_loader("with_vcan", loader)
    module = importlib.util.module_from_spec(spec)
    sys.modules["with_vcan"] = module  # its dataclasses look themselves up here
    loader.exec_module(module)
    return module


with_vcan = _load_with_vcan()


def open_socketcan() -> can.BusABC:
    return can.Bus(interface="socketcan", channel=CHANNEL, ignore_config=True)


@contextlib.contextmanager
def on_one_cpu():
    """This process on one CPU while it sends: the kernel queues a sent frame on the CPU
    that sent it and delivers it from that CPU's queue, so the frames of a sender that
    moves between CPUs can reach the other sockets out of order (their stamps, taken when
    queued, stay in the order sent). Seen in the emulated kernel's two CPUs, more often on
    a busy host."""
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(before)})
    try:
        yield
    finally:
        os.sched_setaffinity(0, before)


# =========================================================================================
# on vcan0
# =========================================================================================
@pytest.mark.vcan
def test_protected_burst_crosses_vcan0_bit_exact_and_in_order():
    """256 E2E-protected CORNER_FL frames, sent in bursts of 32, arrive on a second socket.

    SocketCAN delivers a frame to every other CAN_RAW socket on the interface (local
    loopback) but not back to its sender (CAN_RAW_RECV_OWN_MSGS is off by default). Each
    burst is read before the next is sent, well within the socket receive buffer. The
    sender stays on one CPU (:func:`on_one_cpu`).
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
        with on_one_cpu():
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


def _wait_for_probe(path: Path, payload: bytes, proc: subprocess.Popen, timeout: float = 120.0) -> None:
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
        pytest.fail(f"candump -L {CHANNEL} wrote no probe frame within {timeout:g} s (hang guard)")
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
        argv = [
            "run",
            str(SCENARIO),
            "--interface",
            "socketcan",
            "--channel",
            CHANNEL,
            "--log",
            str(plant_log),
            "--no-realtime",
        ]
        with on_one_cpu():  # the plant sends from this process: its frames in the order sent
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


class _FakeItem:
    def __init__(self, name: str, vcan: bool) -> None:
        self.nodeid = name
        self._vcan = vcan

    def get_closest_marker(self, name: str):
        return object() if (name == vcan_gate.MARK and self._vcan) else None


class _FakeConfig:
    def __init__(self, **options) -> None:
        self.options = {"vcan_beside": True, "collectonly": False, **options}

    def getoption(self, name: str):
        return self.options[name]

    class pluginmanager:  # noqa: N801 - the attribute pytest's Config has
        @staticmethod
        def get_plugin(name: str):
            return None


def _vm_gate(config: _FakeConfig, started: list[str]):
    gate = object.__new__(vcan_gate.VcanGate)  # without __init__'s probe of this machine
    gate.config = config
    gate.decision = vcan_gate.Decision("vm", "test")
    gate.vm_items, gate.batch, gate._thread, gate._started, gate._details_shown_by = [], None, None, 0.0, None

    def run_batch(progress: bool = False):
        started.append(threading.current_thread().name + (" with progress" if progress else ""))
        return vcan_gate.Batch(returncode=0)

    gate._run_batch = run_batch
    return gate


def test_gate_runs_the_vm_beside_the_host_tests_and_relays_its_items_last():
    items = [_FakeItem("a", False), _FakeItem("v1", True), _FakeItem("b", False), _FakeItem("v2", True)]
    started: list[str] = []
    gate = _vm_gate(_FakeConfig(), started)
    gate.pytest_collection_modifyitems(items)
    assert [it.nodeid for it in items] == ["a", "b", "v1", "v2"]  # host tests first, in their order
    gate.pytest_collection_finish(session=None)
    assert gate._thread is not None
    gate._thread.join(timeout=10)
    assert started == ["vcan-vm"] and gate.batch.returncode == 0  # the VM ran in its own thread

    serial_items = [_FakeItem("a", False), _FakeItem("v1", True), _FakeItem("b", False)]
    started = []
    gate = _vm_gate(_FakeConfig(vcan_beside=False), started)  # the default: at the first vcan item
    gate.pytest_collection_modifyitems(serial_items)
    gate.pytest_collection_finish(session=None)
    assert [it.nodeid for it in serial_items] == ["a", "v1", "b"] and gate._thread is None and started == []
    item = serial_items[1]
    hooks = types.SimpleNamespace(
        pytest_runtest_logstart=lambda **kw: None,
        pytest_runtest_logreport=lambda **kw: None,
        pytest_runtest_logfinish=lambda **kw: None,
    )
    item.ihook, item.location, item.keywords = hooks, ("t.py", 1, "v1"), {}
    item.session = types.SimpleNamespace(_setupstate=types.SimpleNamespace(teardown_exact=lambda nextitem: None))
    gate.vm_items = [item]
    assert gate.pytest_runtest_protocol(item, None) is True  # the host waits for the VM there: it hears progress
    assert started == ["MainThread with progress"]


def test_gate_says_each_vcan_test_the_guest_finished_while_the_host_waits(tmp_path):
    """The guest appends one JSON report per phase; the host's :class:`Progress` reads whole
    lines only (a line may be half written) and says each test once its call ended or its
    setup failed."""

    def report(nodeid: str, when: str, outcome: str, duration: float) -> str:
        data = {"$report_type": "TestReport", "nodeid": nodeid, "when": when, "outcome": outcome}
        return json.dumps({**data, "duration": duration}) + "\n"

    path, said = tmp_path / "reports.jsonl", []
    progress = vcan_gate.Progress(path, 3, said.append)
    progress.poll()  # no file yet: the guest is booting
    a_setup, a_call = report("t.py::a", "setup", "passed", 40.2), report("t.py::a", "call", "passed", 12.6)
    path.write_text(a_setup + a_call[:25])  # the call's line half written
    progress.poll()
    assert said == []
    b_setup = report("t.py::b", "setup", "failed", 3.0)
    with open(path, "a") as fh:
        fh.write(a_call[25:] + report("t.py::a", "teardown", "passed", 0.1) + b_setup)
        fh.write(json.dumps({"$report_type": "CollectReport", "nodeid": "t.py"}) + "\n")
    progress.poll()
    assert [line.split(" (")[0] for line in said] == ["vcan: 1/3 t.py::a passed", "vcan: 2/3 t.py::b failed"]
    assert said[0].startswith("vcan: 1/3 t.py::a passed (13 s; ")
    progress.stop()  # never started: reads once more, nothing new
    assert progress.done == 2 and len(said) == 2


def test_load_order_puts_every_dependency_first():
    # the depends= of the Debian 6.1 modules (read with modinfo from linux-image-6.1.0-58-amd64)
    deps = {
        "virtio_ring": [],
        "virtio": ["virtio_ring"],
        "virtio_pci_legacy_dev": [],
        "virtio_pci_modern_dev": [],
        "virtio_pci": ["virtio_ring", "virtio_pci_modern_dev", "virtio_pci_legacy_dev", "virtio"],
        "netfs": [],
        "fscache": ["netfs"],
        "9pnet": [],
        "9pnet_virtio": ["virtio", "9pnet", "virtio_ring"],
        "9p": ["9pnet", "fscache", "netfs"],
        "can": [],
        "can-raw": ["can"],
        "can-isotp": ["can"],
        "can-dev": [],
        "vcan": ["can-dev"],
        "sch_tbf": [],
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
    subprocess.run(
        ["cpio", "-id", "--quiet", "--no-absolute-filenames", "--nonmatching", "dev/console"],
        input=gzip.decompress(image),
        cwd=dest,
        check=True,
    )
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
            splitter.feed(console[i : i + n])
            i += n
        assert bytes(out) == body
        assert splitter.end_code == 42 and splitter.state == "done"


def _tool(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(vcan_gate.VM_TOOL), *args], capture_output=True, text=True, env=env, timeout=120
    )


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


# ----------------------------------------------------------------------- tools/with-vcan
def _never(*_args):
    raise AssertionError("this probe must not be called for this choice")


def test_with_vcan_chooses_native_then_vm_then_none():
    hint = "HINT"
    native = with_vcan.choose(
        native=lambda: (True, "native SocketCAN vcan0"), vm_unavailable=_never, in_vm=False, hint=hint
    )
    assert (native.mode, native.reason, native.hint) == ("native", "native SocketCAN vcan0", "")
    created = with_vcan.choose(
        native=lambda: (True, "native SocketCAN vcan0, set up here as root (...)"),
        vm_unavailable=_never,
        in_vm=False,
        hint=hint,
    )
    assert created.mode == "native" and "set up here as root" in created.reason
    in_vm = with_vcan.choose(native=lambda: (False, "errno 97"), vm_unavailable=lambda: None, in_vm=False, hint=hint)
    assert in_vm.mode == "vm" and "errno 97" in in_vm.reason and in_vm.hint == ""
    none = with_vcan.choose(
        native=lambda: (False, "errno 97"), vm_unavailable=lambda: "qemu is not installed", in_vm=False, hint=hint
    )
    assert none.mode == "none" and "errno 97" in none.reason and "qemu is not installed" in none.reason
    assert none.message.endswith(hint)
    # the options: --vm skips the native probe; --native-only never asks about the VM
    forced = with_vcan.choose(native=_never, vm_unavailable=lambda: None, in_vm=False, force_vm=True, hint=hint)
    assert forced.mode == "vm" and "--vm" in forced.reason
    forced_none = with_vcan.choose(
        native=_never, vm_unavailable=lambda: "not prepared", in_vm=False, force_vm=True, hint=hint
    )
    assert forced_none.mode == "none" and forced_none.hint == hint
    only = with_vcan.choose(
        native=lambda: (False, "no vcan0"), vm_unavailable=_never, in_vm=False, native_only=True, hint=hint
    )
    assert only.mode == "none" and "--native-only" in only.reason and only.hint == hint
    with pytest.raises(ValueError):
        with_vcan.choose(native=_never, vm_unavailable=_never, in_vm=False, force_vm=True, native_only=True)
    # inside the VM: native if its vcan0 works, else none (a broken guest), never a nested VM
    guest = with_vcan.choose(native=lambda: (True, "native SocketCAN vcan0"), vm_unavailable=_never, in_vm=True)
    assert guest.mode == "native"
    broken = with_vcan.choose(
        native=lambda: (False, "no interface vcan0"), vm_unavailable=_never, in_vm=True, hint=hint
    )
    assert broken.mode == "none" and "no nested VM" in broken.reason and broken.hint == ""  # prepare would not help
    nested = with_vcan.choose(native=_never, vm_unavailable=_never, in_vm=True, force_vm=True, hint=hint)
    assert nested.mode == "none" and "no nested VM" in nested.reason


class _FakeHost:
    """A root shell and /sys for ensure_native_vcan: records the commands, applies their effect on vcan0."""

    def __init__(self, sysfs: Path, *, loadable: bool = True, fail: str | None = None) -> None:
        self.sysfs, self.loadable, self.fail = sysfs, loadable, fail
        self.commands: list[str] = []
        self.up = False

    def probe(self, channel: str) -> tuple[bool, str]:
        if self.up:
            return True, f"native SocketCAN {channel}"
        if not (self.sysfs / "class" / "net" / channel).exists():
            return False, f"SocketCAN works but there is no interface {channel}"
        return False, f"{channel} exists but is down"

    def run(self, argv) -> tuple[int, str]:
        line = " ".join(argv)
        self.commands.append(line)
        if self.fail is not None and line.startswith(self.fail):
            return 2, "RTNETLINK answers: Operation not permitted"
        if argv[:2] == ["modprobe", "--dry-run"]:
            return (
                (0, "") if self.loadable else (1, "modprobe: FATAL: Module vcan not found in directory /lib/modules/x")
            )
        if argv[:3] == ["ip", "link", "add"]:
            (self.sysfs / "class" / "net" / argv[4]).mkdir(parents=True)
        if argv[:4] == ["ip", "link", "set", "up"]:
            self.up = (self.sysfs / "class" / "net" / argv[4]).exists()
        return 0, ""


def test_ensure_native_vcan_creates_vcan0_only_as_root_and_only_if_the_kernel_has_vcan(tmp_path):
    def ensure(host: _FakeHost, root: bool = True) -> tuple[bool, str]:
        return vm.ensure_native_vcan("vcan0", probe=host.probe, is_root=root, run_cmd=host.run, sysfs=host.sysfs)

    there = _FakeHost(tmp_path / "a")
    there.up = True
    assert ensure(there) == (True, "native SocketCAN vcan0") and there.commands == []

    user = _FakeHost(tmp_path / "b")
    ok, why = ensure(user, root=False)
    assert not ok and "not root" in why and "no interface vcan0" in why and user.commands == []

    no_module = _FakeHost(tmp_path / "c", loadable=False)
    ok, why = ensure(no_module)
    assert not ok and "Module vcan not found" in why
    assert no_module.commands == ["modprobe --dry-run vcan"]  # asked, changed nothing

    fresh = _FakeHost(tmp_path / "d")
    ok, why = ensure(fresh)
    # the steps of the kernel's vcan documentation, in order; can-raw for the AF_CAN sockets
    assert fresh.commands == [
        "modprobe --dry-run vcan",
        "modprobe vcan",
        "modprobe can-raw",
        "ip link add dev vcan0 type vcan",
        "ip link set up vcan0",
    ]
    assert ok and "set up here as root" in why and "ip link add dev vcan0 type vcan" in why

    loaded_down = _FakeHost(tmp_path / "e")
    for d in ("module/vcan", "module/can_raw", "class/net/vcan0"):
        (loaded_down.sysfs / d).mkdir(parents=True)
    ok, why = ensure(loaded_down)
    assert ok and loaded_down.commands == ["ip link set up vcan0"]  # modules there, interface there: only up

    denied = _FakeHost(tmp_path / "f", fail="ip link add")
    ok, why = ensure(denied)
    assert (
        not ok
        and "`ip link add dev vcan0 type vcan` failed (exit 2: RTNETLINK answers: Operation not permitted)" in why
    )
    assert denied.commands[-1] == "ip link add dev vcan0 type vcan"  # stopped there


def test_with_vcan_writable_shares_add_the_current_folder_unless_shared_or_above_the_job_folder(tmp_path):
    work = tmp_path / "work"
    assert with_vcan.writable_shares(work, work, []) == []
    assert with_vcan.writable_shares(work / "sub", work, []) == []
    assert with_vcan.writable_shares(tmp_path / "elsewhere", work, []) == [tmp_path / "elsewhere"]
    assert with_vcan.writable_shares(tmp_path / "x" / "y", work, [tmp_path / "x"]) == [tmp_path / "x"]
    assert with_vcan.writable_shares(Path("/"), work, []) == []  # it would hide the job script in /tmp
    assert with_vcan.writable_shares(Path("/tmp"), work, []) == []


def test_with_vcan_guest_environment_is_the_hosts_without_its_session():
    host = {
        "PATH": "/usr/bin:/bin",
        "HOME": "/home/u",
        "MY_SETTING": "x y",
        "DISPLAY": ":0",
        "TMPDIR": "/tmp/u",
        "SSH_AUTH_SOCK": "/run/agent",
        "MAKEFLAGS": "-j2 --jobserver-auth=3,4",
        "BASH_FUNC_f%%": "() { :; }",
    }
    env = with_vcan.guest_env(host, vm.PROJECT_ROOT)
    assert env["MY_SETTING"] == "x y" and env["HOME"] == "/home/u"
    assert not {"DISPLAY", "TMPDIR", "SSH_AUTH_SOCK", "MAKEFLAGS", "BASH_FUNC_f%%"} & env.keys()
    assert env[vm.MARKER_ENV] == "1" and env["PATH"].endswith("/usr/bin:/bin")
    assert env["ECU_FDI_NO_JIT"] == "0"  # the kernels compiled in the emulator (the host fills its cache)
    assert with_vcan.guest_env({**host, "ECU_FDI_NO_JIT": "1"}, vm.PROJECT_ROOT)["ECU_FDI_NO_JIT"] == "1"
    # numba's cache of the guest is its own, never the host's __pycache__ (shared writable over 9p)
    assert with_vcan.guest_env({**host, "NUMBA_CACHE_DIR": "/x"}, vm.PROJECT_ROOT)["NUMBA_CACHE_DIR"] != "/x"
    assert vm.guest_numba_cache(vm.PROJECT_ROOT, vm.PROJECT_ROOT / ".vcan-vm") == str(
        (vm.PROJECT_ROOT / ".vcan-vm" / "numba-cache").resolve()
    )
    assert vm.guest_numba_cache(vm.PROJECT_ROOT, Path("/var/cache/vcan-vm")) == "/tmp/.cache/numba"
    other = with_vcan.guest_env(host, vm.PROJECT_ROOT, vm_dir=vm.PROJECT_ROOT / "vm2")  # --vm-dir
    assert other["NUMBA_CACHE_DIR"] == str((vm.PROJECT_ROOT / "vm2" / "numba-cache").resolve())
    assert "NO_COLOR" not in env
    assert with_vcan.guest_env(host, vm.PROJECT_ROOT, host_tty=False)["NO_COLOR"] == "1"  # a log, not a terminal
    assert "NO_COLOR" not in with_vcan.guest_env({**host, "FORCE_COLOR": "1"}, vm.PROJECT_ROOT, host_tty=False)


def test_the_host_compiles_the_guests_numba_kernels_for_its_baseline_cpu(tmp_path):
    """The guest's numba targets the x86-64 baseline and its cache outlives the boot, so the host
    fills it before a boot, the plant's kernels and the ECU's (70 s of the emulated CPU saved
    in a fresh clone for the plant's alone); a second fill
    finds every kernel there (numba's cache key, CPU included, is the same each time)."""
    env = vm.guest_environment({"PATH": "/usr/bin:/bin"}, workdir=tmp_path, vm_dir=tmp_path / "vm")
    assert env["NUMBA_CPU_NAME"] == vm.GUEST_NUMBA_CPU == "x86-64"
    cache = Path(env["NUMBA_CACHE_DIR"])
    said = vm.warm_numba_cache(env, tmp_path, python=sys.executable)
    assert said.startswith(f"the guest's numba kernels are in {cache} "), said
    files = sorted(p.name for p in cache.rglob("*.nb[ic]"))
    kernels = ("model.integrate_road", "model._rhs", "packing._pack", "residuals._generator_tick", "sequential._cusums")
    for kernel in kernels:
        assert any(name.startswith(kernel + "-") and name.endswith(".nbi") for name in files), (kernel, files)
    assert vm.warm_numba_cache(env, tmp_path, python=sys.executable).startswith("the guest's numba kernels are in ")
    assert sorted(p.name for p in cache.rglob("*.nb[ic]")) == files  # found, not compiled again
    # a cache in the guest's tmpfs (a VM folder outside the work folder) cannot be filled
    outside = vm.guest_environment({"PATH": "/usr/bin:/bin"}, workdir=tmp_path / "w", vm_dir=tmp_path / "vm")
    assert vm.warm_numba_cache(outside, tmp_path / "w", python=sys.executable) == (
        "guest numba cache not shared: the guest compiles its kernels"
    )
    broken = vm.warm_numba_cache(env, tmp_path, python=str(tmp_path / "no-python"))
    assert broken.startswith("could not compile the guest's kernels on the host (") and broken.endswith(
        "the guest compiles them"
    )


def _with_vcan(
    *args: str, env: dict[str, str] | None = None, cwd: Path = vm.PROJECT_ROOT, timeout: float = 120
) -> subprocess.CompletedProcess:
    return subprocess.run([str(WITH_VCAN), *args], capture_output=True, text=True, env=env, cwd=cwd, timeout=timeout)


def test_with_vcan_help_names_the_modes_the_options_and_the_exit_codes():
    assert os.access(WITH_VCAN, os.X_OK) and WITH_VCAN.read_text().startswith("#!/usr/bin/env python3\n")
    helped = _with_vcan("--help")
    assert helped.returncode == 0 and helped.stderr == ""
    for word in (
        "native",
        "vm\n",
        "none\n",
        "modprobe vcan",
        "ip link add dev vcan0 type vcan",
        "emulated kernel",
        "--timeout",
        "--vm",
        "--native-only",
        "--share-rw",
        "--prepare",
        vm.VM_DIR_ENV,
        vm.MARKER_ENV,
    ):
        assert word in helped.stdout, word
    for code in (with_vcan.EXIT_NO_VCAN, with_vcan.EXIT_TIMEOUT, with_vcan.EXIT_VM_FAILED):
        assert re.search(rf"^  {code} ", helped.stdout, re.M), code
    assert len({with_vcan.EXIT_NO_VCAN, with_vcan.EXIT_TIMEOUT, with_vcan.EXIT_VM_FAILED, 0, 1, 2}) == 6
    no_command = _with_vcan("--vm")
    assert no_command.returncode == 2 and "no COMMAND" in no_command.stderr


def _assert_says_how_to_enable(result: subprocess.CompletedProcess, marker: Path, prepare: str) -> None:
    assert result.returncode == with_vcan.EXIT_NO_VCAN, result.stderr
    assert result.stderr.startswith("with-vcan: error: cannot get vcan0: ") and "Traceback" not in result.stderr
    assert f"`{prepare}`" in result.stderr
    assert "ip link add dev vcan0 type vcan" in result.stderr
    assert not marker.exists(), "the command ran although there was no vcan0"


def test_with_vcan_without_vcan0_or_vm_exits_69_and_says_how_to_enable_it(tmp_path):
    empty = tmp_path / "no-vm"
    empty.mkdir()
    marker = tmp_path / "ran"
    command = ["sh", "-c", f"touch {marker}"]
    forced = _with_vcan("--vm", "--vm-dir", str(empty), "--", *command)  # --vm: no native probe at all
    _assert_says_how_to_enable(forced, marker, f"python3 tools/vcan_vm.py prepare --dir {empty}")
    assert f"the VM is not prepared in {empty}" in forced.stderr


@pytest.mark.skipif(
    vm.native_vcan()[0] or (os.geteuid() == 0 and vm.vcan_module()[0]),
    reason="vcan0 exists or could be created natively here, so with-vcan would not refuse",
)
def test_with_vcan_on_a_kernel_without_can_refuses_natively_and_without_a_vm(tmp_path):
    empty = tmp_path / "no-vm"
    empty.mkdir()
    marker = tmp_path / "ran"
    command = ["sh", "-c", f"touch {marker}"]
    by_env = _with_vcan(*command, env={**os.environ, vm.VM_DIR_ENV: str(empty)})
    # with the variable still set, the plain prepare command prepares that folder
    _assert_says_how_to_enable(by_env, marker, "python3 tools/vcan_vm.py prepare")
    assert vm.native_vcan()[1] in by_env.stderr and f"the VM is not prepared in {empty}" in by_env.stderr
    native_only = _with_vcan("--native-only", "--vm-dir", str(empty), *command)
    _assert_says_how_to_enable(native_only, marker, f"python3 tools/vcan_vm.py prepare --dir {empty}")
    assert "--native-only" in native_only.stderr


@pytest.mark.skipif(
    vm.vm_unavailable() is not None or os.environ.get(vm.MARKER_ENV) == "1",
    reason="the vcan VM is not prepared here (python3 tools/vcan_vm.py prepare), or this is the VM",
)
def test_with_vcan_runs_a_command_in_the_vm_and_returns_its_exit_code(tmp_path):
    """One VM run end to end, through tools/with-vcan (so through vcan_vm.run too).

    Evidence: the guest's stdout and stderr reach the host's stdout, without boot noise;
    the exit code comes back; the --share-rw folder is writable; the marker and the host's
    environment are there; vcan0 is a CAN interface (ARPHRD_CAN = 280); and a nested
    with-vcan in the guest takes the native path (exec) and passes the exit code 3 through.
    """
    script = (
        'cat /sys/class/net/vcan0/type > "$1/type"; echo "$FDI_VCAN_VM" > "$1/marker"; pwd > "$1/cwd"; '
        'echo "$WITH_VCAN_TEST_VALUE" > "$1/env"; printf "to stdout\\n"; echo "to stderr" >&2; '
        "exec tools/with-vcan sh -c 'ip -details link show vcan0 && exit 3'"
    )
    env = {**os.environ, "WITH_VCAN_TEST_VALUE": "passed through"}
    result = _with_vcan(
        "--vm",
        "-v",
        "--timeout",
        "240",
        "--share-rw",
        str(tmp_path),
        "--",
        "sh",
        "-c",
        script,
        "sh",
        str(tmp_path),
        env=env,
        timeout=300,
    )
    assert result.returncode == 3, f"{result.stdout}\n{result.stderr}"
    host_says = [line for line in result.stderr.splitlines() if line.startswith("with-vcan: emulated kernel")]
    assert len(host_says) == 1 and "--vm given" in host_says[0]
    assert re.search(r"with-vcan: VM boot \d+\.\d s, command \d+\.\d s, total \d+\.\d s", result.stderr)
    assert result.stdout.startswith("to stdout\nto stderr\nwith-vcan: native vcan0: native SocketCAN vcan0\n")
    assert re.search(r"^\d+: vcan0: <NOARP,UP,LOWER_UP>.*\n\s+link/can", result.stdout, re.M), result.stdout
    assert "@@vcan-vm" not in result.stdout and "Power down" not in result.stdout  # no boot noise on stdout
    assert (tmp_path / "type").read_text().strip() == "280"  # ARPHRD_CAN: a CAN interface
    assert (tmp_path / "marker").read_text().strip() == "1"
    assert (tmp_path / "cwd").read_text().strip() == str(vm.PROJECT_ROOT)
    assert (tmp_path / "env").read_text().strip() == "passed through"
