#!/usr/bin/env python3
"""A real Linux SocketCAN ``vcan0`` on machines whose kernel has no CAN.

Our development and CI machines run a kernel built without CAN: ``AF_CAN`` sockets fail
with errno 97 and ``ip link add vcan0 type vcan`` is refused. This tool boots a stock
Debian kernel (which has CAN, CAN_RAW and VCAN as modules) under ``qemu-system-x86_64
-accel tcg`` (KVM guests hang here), brings ``vcan0`` up in it and runs one command there,
with the host's own files, so nothing is installed in the guest:

* the host root ``/`` is shared read-only over virtio-9p and becomes the guest's root
  (in a chroot), so the host's Python, venv and can-utils run unchanged;
* the project directory (and any ``--share-rw`` directory) is shared writable at its own
  path, so logs and reports that the command writes appear on the host;
* ``/tmp`` and ``/dev/shm`` are guest tmpfs; the guest has no network (``-net none``),
  only ``lo`` and ``vcan0``.

Subcommands:

``prepare``
    ``apt-get download`` the kernel named by ``apt-cache depends linux-image-amd64``,
    unpack it with ``dpkg -x`` into a scratch folder (never installed: that would run
    boot-loader hooks on the host), and build a gzip'ed ``newc`` initramfs holding a
    static busybox, the needed kernel modules and an ``/init`` script. Cached: a second
    call that finds the same kernel and the same initramfs inputs does nothing.
``run [--timeout S] -- CMD ARGS...``
    boots the VM (about 6 s here), runs CMD in the guest with the working directory and
    environment essentials of the host (PATH with the venv, HOME, LANG, ...) plus
    ``FDI_VCAN_VM=1``, streams CMD's output to stdout and exits with CMD's exit code.
``status``
    says whether a native ``vcan0`` exists, whether the VM is prepared, and what the
    ``vcan`` tests and ``tools/with-vcan`` will therefore do.

``tools/with-vcan COMMAND...`` is the user-facing front end: it runs COMMAND natively
where ``vcan0`` exists or can be created (:func:`ensure_native_vcan`), else through
:func:`run`; the pytest gate (``tests/vcan_gate.py``) makes the same choice.

The VM folder is ``.vcan-vm`` in the project, or ``$FDI_VCAN_VM_DIR`` if that is set.

How the guest boots (the ``/init`` of the initramfs): mount proc/sys/devtmpfs, ``insmod``
the modules in dependency order (virtio_ring before virtio, otherwise "unknown symbol"),
create ``vcan0``, mount the 9p shares, print a begin marker, ``chroot`` into the host root
and run the job script that the host wrote into the job share, write CMD's exit code into
that share, print an end marker and ``poweroff -f``. Any failure of init powers off too
(or panics, and ``panic=-1`` with ``-no-reboot`` ends qemu), so a broken VM ends instead
of hanging; the host adds a timeout on top.

This file uses the standard library only and does not import the project, so CI can run
it with the system Python before the project's venv exists. Its errors are
:class:`VmError` (printed as ``error: ...``, exit 2), not the project's ``FdiError``.

Python in the guest computes 10-30x slower than on the host (TCG emulation; 15x measured
idle by tools/bench_live.py, more beside other work), and each
file it opens over 9p costs milliseconds, so imports take seconds: keep what runs there
short, and in few processes. (Importing the live ECU there takes about 6 s, 10 s for the
first process after the boot; it took 18 s and 41 s while the commands still imported
python-can's eager asammdf, ``scipy.stats`` and ``scipy.optimize``.)
The plant's and the ECU's numba kernels are compiled on the host, for the x86-64 baseline, into
the guest's cache before each boot (:func:`warm_numba_cache`): compiling the plant's on the
emulated CPU took about 70 s of the first HIL test in every fresh clone.
"""

from __future__ import annotations

import argparse
import errno
import gzip
import hashlib
import json
import lzma
import os
import re
import secrets
import select
import shlex
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

PROJECT_ROOT = Path(__file__).resolve().parent.parent
#: Environment variable naming another VM folder (read by this tool, tools/with-vcan and the gate).
VM_DIR_ENV = "FDI_VCAN_VM_DIR"
DEFAULT_DIR = Path(os.environ.get(VM_DIR_ENV) or PROJECT_ROOT / ".vcan-vm").resolve()

#: The meta package whose dependency names the current kernel image package.
KERNEL_META_PACKAGE = "linux-image-amd64"

#: Modules the guest loads, in this order (each one's dependencies come first; the order
#: is re-derived from the modules' own ``depends=`` at prepare time and checked).
INSMOD_ORDER: tuple[str, ...] = (
    "virtio_ring",
    "virtio",
    "virtio_pci_legacy_dev",
    "virtio_pci_modern_dev",
    "virtio_pci",
    "netfs",
    "fscache",
    "9pnet",
    "9pnet_virtio",
    "9p",
    "can",
    "can-raw",
    "can-isotp",  # the kernel ISO-TP socket under the UDS server (ecu_fdi/shell/uds.py)
    "can-dev",
    "vcan",
    "sch_tbf",  # a token-bucket qdisc on vcan0 makes a full TX queue (ENOBUFS) for the tests
)

#: Debian packages the VM needs on the host (for the messages that say how to fix things).
HOST_PACKAGES = "qemu-system-x86 busybox-static can-utils"

#: Environment variable set to ``1`` for the command run in the guest.
MARKER_ENV = "FDI_VCAN_VM"

#: Guest path where the job share (job script, exit code) is mounted inside the chroot.
GUEST_JOB_DIR = "/tmp/vcan-job"

#: Host environment variables passed to the guest command (when set on the host).
FORWARDED_ENV: tuple[str, ...] = (
    "PATH",
    "HOME",
    "USER",
    "LOGNAME",
    "LANG",
    "LANGUAGE",
    "LC_ALL",
    "LC_CTYPE",
    "TZ",
    "TERM",
    "VIRTUAL_ENV",
    "PYTHONPATH",
    "PYTHONHASHSEED",
    "PYTHONDONTWRITEBYTECODE",
    "PYTHONWARNINGS",
    "CI",
)

#: Bump when the initramfs layout or the init script changes in a way the hash misses.
BUILD_FORMAT = 1

MANIFEST = "manifest.json"
QEMU = "qemu-system-x86_64"
P9_OPTIONS = "trans=virtio,version=9p2000.L,msize=262144"

EXIT_TOOL_ERROR = 2
EXIT_TIMEOUT = 124


class VmError(Exception):
    """The VM cannot be prepared or run; the message says what is missing and how to fix it."""


# --------------------------------------------------------------------------- the guest init

INIT_SCRIPT = r"""#!/bin/busybox sh
# /init of the vcan VM, written by tools/vcan_vm.py (see its docstring).
/bin/busybox mkdir -p /bin /sbin /usr/bin /usr/sbin
/bin/busybox --install -s
export PATH=/bin:/sbin:/usr/bin:/usr/sbin
mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev
token=none
fail() {
    echo "vcan-vm init: error: $*"
    dmesg | tail -n 40
    echo "@@vcan-vm:$token:fail@@"
    poweroff -f
}
# raw newlines on the console: the host receives the command's bytes unchanged
stty -onlcr 2>/dev/null
# dependency order (virtio_ring before virtio, otherwise "unknown symbol")
while read -r mod; do
    insmod "/lib/modules/$mod.ko" || fail "insmod $mod"
done < /lib/modules/order
ip link set lo up || fail "ip link set lo up"
ip link add dev vcan0 type vcan || fail "ip link add dev vcan0 type vcan"
ip link set up vcan0 || fail "ip link set up vcan0"
# the shares are used by this VM alone while it runs: cache=loose (page and metadata cache)
# makes Python's imports several times faster; `sync` below writes the guest's writes back
P9="@P9_OPTIONS@"
mount -t 9p -o "$P9" job /job || fail "mount the job share"
token=$(cat /job/token)
mount -t 9p -o "$P9,ro,cache=loose" hostroot /mnt || fail "mount the host root share"
mount -t proc proc /mnt/proc || fail "mount /proc in the chroot"
mount -t sysfs sysfs /mnt/sys || fail "mount /sys in the chroot"
mount -o bind /dev /mnt/dev || fail "bind /dev in the chroot"
mkdir -p /dev/shm && mount -t tmpfs -o mode=1777 tmpfs /dev/shm || fail "mount /dev/shm"
mount -t tmpfs -o mode=1777 tmpfs /mnt/tmp || fail "mount /tmp in the chroot"
mkdir -p /mnt@GUEST_JOB_DIR@ && mount -o bind /job /mnt@GUEST_JOB_DIR@ || fail "bind the job share"
while read -r tag path; do
    mkdir -p "/mnt$path" 2>/dev/null
    mount -t 9p -o "$P9,cache=loose" "$tag" "/mnt$path" || fail "mount share $tag on $path"
done < /job/mounts
echo "@@vcan-vm:$token:begin@@"
chroot /mnt /bin/sh @GUEST_JOB_DIR@/job.sh </dev/null
rc=$?
echo "$rc" > /job/rc
echo "@@vcan-vm:$token:end:$rc@@"
sync
poweroff -f
""".replace("@P9_OPTIONS@", P9_OPTIONS).replace("@GUEST_JOB_DIR@", GUEST_JOB_DIR)


# --------------------------------------------------------------------------- small helpers


def _log(msg: str) -> None:
    print(f"vcan_vm: {msg}", file=sys.stderr, flush=True)


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _run_tool(argv: Sequence[str], cwd: Path | None = None, what: str = "") -> str:
    """Run a host tool; its stdout, or VmError with its stderr if it fails or is missing."""
    try:
        proc = subprocess.run(list(argv), cwd=cwd, capture_output=True, text=True, check=False)
    except FileNotFoundError:
        raise VmError(
            f"{argv[0]} not found ({what or 'needed by prepare'}); this tool needs Debian's apt and dpkg"
        ) from None
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-5:]
        raise VmError(f"`{shlex.join(argv)}` failed (exit {proc.returncode}): " + " | ".join(tail))
    return proc.stdout


# --------------------------------------------------------------------------- ELF reading


def _elf64(blob: bytes, what: str) -> None:
    if blob[:4] != b"\x7fELF" or blob[4] != 2 or blob[5] != 1:
        raise VmError(f"{what}: expected a little-endian 64-bit ELF file, got something else")


def elf_section(blob: bytes, name: str, what: str) -> bytes | None:
    """The contents of section ``name`` of a 64-bit little-endian ELF file, or None."""
    _elf64(blob, what)
    shoff = struct.unpack_from("<Q", blob, 0x28)[0]
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", blob, 0x3A)
    headers = [struct.unpack_from("<IIQQQQ", blob, shoff + i * shentsize) for i in range(shnum)]
    _, _, _, _, str_off, str_size = headers[shstrndx]
    names = blob[str_off : str_off + str_size]
    wanted = name.encode()
    for sh_name, _type, _flags, _addr, offset, size in headers:
        end = names.index(b"\0", sh_name)
        if names[sh_name:end] == wanted:
            return blob[offset : offset + size]
    return None


def elf_is_static(blob: bytes, what: str) -> bool:
    """True if the ELF executable has no program interpreter (PT_INTERP), i.e. is static."""
    _elf64(blob, what)
    phoff = struct.unpack_from("<Q", blob, 0x20)[0]
    phentsize, phnum = struct.unpack_from("<HH", blob, 0x36)
    pt_interp = 3
    return all(struct.unpack_from("<I", blob, phoff + i * phentsize)[0] != pt_interp for i in range(phnum))


def modinfo(blob: bytes, what: str) -> dict[str, str]:
    """The ``key=value`` strings of a kernel module's ``.modinfo`` section."""
    section = elf_section(blob, ".modinfo", what)
    if section is None:
        raise VmError(f"{what}: not a kernel module (no .modinfo section)")
    info: dict[str, str] = {}
    for item in section.split(b"\0"):
        key, sep, value = item.partition(b"=")
        if sep:
            info.setdefault(key.decode(errors="replace"), value.decode(errors="replace"))
    return info


def _norm(module: str) -> str:
    return module.replace("-", "_")


def module_payload(path: Path) -> bytes:
    """The plain ELF of a module file (``.ko``, ``.ko.xz`` or ``.ko.gz``); busybox insmod wants it plain."""
    raw = path.read_bytes()
    if path.name.endswith(".ko.xz"):
        return lzma.decompress(raw)
    if path.name.endswith(".ko.gz"):
        return gzip.decompress(raw)
    if path.name.endswith(".ko.zst"):
        zstd = shutil.which("zstd")
        if zstd is None:
            raise VmError(f"{path}: zstd-compressed module; install zstd (apt-get install zstd)")
        return subprocess.run([zstd, "-dc", str(path)], capture_output=True, check=True).stdout
    return raw


def resolve_load_order(wanted: Sequence[str], depends: Callable[[str], Sequence[str]]) -> list[str]:
    """Modules to insmod, dependencies first, keeping ``wanted``'s order where it is free.

    Depth-first post-order: each module is preceded by everything it depends on.
    Raises VmError on a dependency cycle.
    """
    order: list[str] = []
    done: set[str] = set()
    active: list[str] = []

    def visit(name: str) -> None:
        key = _norm(name)
        if key in done:
            return
        if key in (_norm(a) for a in active):
            raise VmError(f"kernel modules: dependency cycle {' -> '.join([*active, name])}")
        active.append(name)
        for dep in depends(name):
            visit(dep)
        active.pop()
        done.add(key)
        order.append(name)

    for name in wanted:
        visit(name)
    return order


# --------------------------------------------------------------------------- initramfs


class Newc:
    """Writer of a ``newc`` (SVR4 without CRC) cpio archive, the format of an initramfs.

    Written here rather than with ``cpio`` so that the archive needs no staging tree, can
    hold a ``/dev/console`` node without mknod, and is byte-for-byte reproducible (all
    mtimes 0, uid/gid 0).
    """

    def __init__(self) -> None:
        self._parts: list[bytes] = []
        self._ino = 1

    def _entry(self, name: str, mode: int, data: bytes = b"", nlink: int = 1, rdev: tuple[int, int] = (0, 0)) -> None:
        name_z = name.encode() + b"\0"
        fields = (self._ino, mode, 0, 0, nlink, 0, len(data), 0, 0, rdev[0], rdev[1], len(name_z), 0)
        header = b"070701" + "".join(f"{v:08X}" for v in fields).encode()
        self._ino += 1
        blob = header + name_z
        blob += b"\0" * (-len(blob) % 4)  # header+name padded to 4 bytes
        blob += data + b"\0" * (-len(data) % 4)  # file data padded to 4 bytes
        self._parts.append(blob)

    def directory(self, name: str) -> None:
        self._entry(name, 0o040755, nlink=2)

    def file(self, name: str, data: bytes, perm: int = 0o644) -> None:
        self._entry(name, 0o100000 | perm, data)

    def char_device(self, name: str, major: int, minor: int) -> None:
        self._entry(name, 0o020600, rdev=(major, minor))

    def finish(self) -> bytes:
        """The archive with its trailer."""
        self._ino = 0
        self._entry("TRAILER!!!", 0)
        return b"".join(self._parts)


def build_initramfs(busybox: bytes, modules: Sequence[tuple[str, bytes]], init: str = INIT_SCRIPT) -> bytes:
    """The gzip'ed newc initramfs: ``/init``, ``/bin/busybox``, ``/lib/modules/*.ko`` and their load order."""
    cpio = Newc()
    for d in ("bin", "dev", "proc", "sys", "mnt", "job", "lib", "lib/modules"):
        cpio.directory(d)
    cpio.char_device("dev/console", 5, 1)  # the kernel opens it for init's stdio
    cpio.file("init", init.encode(), 0o755)
    cpio.file("bin/busybox", busybox, 0o755)
    for name, payload in modules:
        cpio.file(f"lib/modules/{name}.ko", payload)
    cpio.file("lib/modules/order", "".join(f"{name}\n" for name, _ in modules).encode())
    return gzip.compress(cpio.finish(), compresslevel=9, mtime=0)


# --------------------------------------------------------------------------- prepare


@dataclass(frozen=True)
class Prepared:
    """A prepared VM: kernel image and initramfs in the VM folder."""

    vm_dir: Path
    kernel_package: str
    kernel_version: str
    vmlinuz: Path
    initrd: Path
    modules: tuple[str, ...]


def find_busybox() -> Path:
    """The static busybox of busybox-static (the dynamic one cannot run in the initramfs)."""
    candidates = [Path("/bin/busybox"), Path("/usr/bin/busybox")]
    which = shutil.which("busybox")
    if which:
        candidates.append(Path(which))
    for path in candidates:
        if path.is_file():
            if elf_is_static(path.read_bytes(), str(path)):
                return path.resolve()
            raise VmError(
                f"{path} is dynamically linked; the initramfs needs a static one: apt-get install busybox-static"
            )
    raise VmError("busybox not found; the initramfs needs it: apt-get install busybox-static")


def kernel_package() -> str:
    """The current kernel image package, e.g. ``linux-image-6.1.0-58-amd64``."""
    out = _run_tool(["apt-cache", "depends", KERNEL_META_PACKAGE], what="to find the current kernel")
    found = re.findall(r"Depends:\s*(linux-image-[0-9]\S*)", out)
    if not found:
        raise VmError(
            f"`apt-cache depends {KERNEL_META_PACKAGE}` names no kernel image package; run `apt-get update` first"
        )
    return found[0]


def load_prepared(vm_dir: Path = DEFAULT_DIR) -> Prepared:
    """The prepared VM in ``vm_dir``; VmError saying how to prepare it if it is not there."""
    how = f"run `python3 tools/vcan_vm.py prepare --dir {vm_dir}` (needs apt packages {HOST_PACKAGES})"
    path = vm_dir / MANIFEST
    try:
        manifest = json.loads(path.read_text())
        prepared = Prepared(
            vm_dir,
            manifest["kernel_package"],
            manifest["kernel_version"],
            vm_dir / manifest["vmlinuz"],
            vm_dir / manifest["initrd"],
            tuple(manifest["modules"]),
        )
    except FileNotFoundError:
        raise VmError(f"the VM is not prepared ({path} is missing): {how}") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise VmError(f"{path}: unreadable manifest ({exc!r}): {how}") from None
    for file in (prepared.vmlinuz, prepared.initrd):
        if not file.is_file():
            raise VmError(f"the VM is not prepared ({file} is missing): {how}")
    return prepared


def _inputs_key(busybox: bytes) -> str:
    return _sha256(json.dumps([BUILD_FORMAT, INSMOD_ORDER, _sha256(INIT_SCRIPT.encode()), _sha256(busybox)]).encode())


def prepare(
    vm_dir: Path = DEFAULT_DIR, package: str | None = None, force: bool = False, log: Callable[[str], None] = _log
) -> Prepared:
    """Download and unpack the kernel and build the initramfs in ``vm_dir`` (cached)."""
    busybox_path = find_busybox()
    busybox = busybox_path.read_bytes()
    inputs = _inputs_key(busybox)
    try:
        package = package or kernel_package()
    except VmError as exc:
        try:
            prepared = load_prepared(vm_dir)
        except VmError:
            raise exc from None
        log(f"cannot check for a newer kernel ({exc}); keeping {prepared.kernel_package}")
        package = prepared.kernel_package
    manifest_path = vm_dir / MANIFEST
    if not force and manifest_path.is_file():
        try:
            prepared = load_prepared(vm_dir)
            same = json.loads(manifest_path.read_text()).get("inputs") == inputs
        except VmError:
            same = False
        if same and prepared.kernel_package == package:
            log(f"up to date: {prepared.kernel_package}, {prepared.initrd.name} in {vm_dir}")
            return prepared

    debs = vm_dir / "debs"
    debs.mkdir(parents=True, exist_ok=True)
    deb = next(iter(sorted(debs.glob(f"{package}_*.deb"))), None)
    if deb is None:
        log(f"downloading {package} (apt-get download)")
        _run_tool(["apt-get", "download", package], cwd=debs, what="to download the kernel")
        deb = next(iter(sorted(debs.glob(f"{package}_*.deb"))), None)
        if deb is None:
            raise VmError(f"apt-get download {package} left no {package}_*.deb in {debs}")
    else:
        log(f"using the downloaded {deb.name}")

    with tempfile.TemporaryDirectory(prefix="scratch-", dir=vm_dir) as scratch_name:
        scratch = Path(scratch_name)
        log(f"unpacking {deb.name} into a scratch folder (dpkg -x; not installed)")
        _run_tool(["dpkg", "-x", str(deb), str(scratch)], what="to unpack the kernel")
        versions = sorted(p.name for p in (scratch / "lib" / "modules").iterdir() if p.is_dir())
        if len(versions) != 1:
            raise VmError(f"{deb.name}: expected one folder in lib/modules, got {versions}")
        version = versions[0]
        vmlinuz_src = scratch / "boot" / f"vmlinuz-{version}"
        if not vmlinuz_src.is_file():
            raise VmError(f"{deb.name}: expected boot/vmlinuz-{version}, not found")
        index: dict[str, Path] = {}
        for ko in (scratch / "lib" / "modules" / version).rglob("*.ko*"):
            index.setdefault(_norm(ko.name.split(".ko")[0]), ko)
        infos: dict[str, dict[str, str]] = {}

        def info(name: str) -> dict[str, str]:
            key = _norm(name)
            if key not in infos:
                if key not in index:
                    raise VmError(
                        f"{deb.name}: kernel module {name} not found (is it built as a module, =m, in this kernel?)"
                    )
                infos[key] = modinfo(module_payload(index[key]), str(index[key]))
            return infos[key]

        def depends(name: str) -> list[str]:
            return [d for d in info(name).get("depends", "").split(",") if d]

        order = resolve_load_order(INSMOD_ORDER, depends)
        if [_norm(m) for m in order] != [_norm(m) for m in INSMOD_ORDER]:
            log(f"note: this kernel needs the load order {' '.join(order)}")
        modules = []
        for name in order:
            path = index[_norm(name)]
            vermagic = info(name).get("vermagic", "")
            if not vermagic.startswith(version + " "):
                raise VmError(f"{path}: expected vermagic of {version}, got {vermagic!r}")
            modules.append((path.name.split(".ko")[0], module_payload(path)))
        log(f"building the initramfs: busybox ({busybox_path}), {len(modules)} modules, /init")
        initrd_bytes = build_initramfs(busybox, modules)
        vmlinuz_name, initrd_name = f"vmlinuz-{version}", f"initrd-{version}.gz"
        shutil.copyfile(vmlinuz_src, vm_dir / (vmlinuz_name + ".tmp"))
        os.replace(vm_dir / (vmlinuz_name + ".tmp"), vm_dir / vmlinuz_name)
        (vm_dir / (initrd_name + ".tmp")).write_bytes(initrd_bytes)
        os.replace(vm_dir / (initrd_name + ".tmp"), vm_dir / initrd_name)

    manifest = {
        "kernel_package": package,
        "kernel_version": version,
        "deb": deb.name,
        "vmlinuz": vmlinuz_name,
        "initrd": initrd_name,
        "initrd_sha256": _sha256(initrd_bytes),
        "modules": [name for name, _ in modules],
        "inputs": inputs,
    }
    (vm_dir / (MANIFEST + ".tmp")).write_text(json.dumps(manifest, indent=1) + "\n")
    os.replace(vm_dir / (MANIFEST + ".tmp"), manifest_path)
    # drop what an older kernel left behind
    keep = {vmlinuz_name, initrd_name, MANIFEST}
    for old in [*vm_dir.glob("vmlinuz-*"), *vm_dir.glob("initrd-*")]:
        if old.name not in keep:
            old.unlink()
    for old in debs.glob("*.deb"):
        if old.name != deb.name:
            old.unlink()
    log(f"prepared {package}: {vm_dir / vmlinuz_name}, {vm_dir / initrd_name} ({len(initrd_bytes) // 1024} KiB)")
    return load_prepared(vm_dir)


# --------------------------------------------------------------------------- native probe


def native_vcan(channel: str = "vcan0") -> tuple[bool, str]:
    """Whether this kernel has SocketCAN with ``channel`` up, and why not if it has not."""
    af_can = getattr(socket, "AF_CAN", None)
    if af_can is None:
        return False, "this Python has no socket.AF_CAN"
    try:
        sock = socket.socket(af_can, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        if exc.errno == errno.EAFNOSUPPORT:
            return False, "this kernel has no SocketCAN (AF_CAN socket: errno 97)"
        return False, f"cannot open an AF_CAN socket: {exc}"
    with sock:
        try:
            socket.if_nametoindex(channel)
        except OSError:
            return False, f"SocketCAN works but there is no interface {channel}"
        try:
            flags = int(Path(f"/sys/class/net/{channel}/flags").read_text(), 16)
        except (OSError, ValueError):
            flags = 1
        if not flags & 0x1:  # IFF_UP
            return False, f"{channel} exists but is down (ip link set up {channel})"
        try:
            sock.bind((channel,))
        except OSError as exc:
            return False, f"cannot bind a CAN_RAW socket to {channel}: {exc}"
    return True, f"native SocketCAN {channel}"


def _run_quiet(argv: Sequence[str]) -> tuple[int, str]:
    """Run a host command; its exit code and its last output line (127 if it is missing)."""
    try:
        proc = subprocess.run(list(argv), capture_output=True, text=True, check=False, timeout=60)
    except FileNotFoundError:
        return 127, f"{argv[0]} not found"
    except subprocess.TimeoutExpired:
        return 124, f"`{shlex.join(argv)}` hung for 60 s"
    lines = (proc.stderr or proc.stdout).strip().splitlines()
    return proc.returncode, lines[-1] if lines else ""


def vcan_module(
    *, run_cmd: Callable[[Sequence[str]], tuple[int, str]] = _run_quiet, sysfs: Path = Path("/sys")
) -> tuple[bool, str]:
    """Whether this kernel has the ``vcan`` driver: loaded or built in (``/sys/module/vcan``), or loadable."""
    if (sysfs / "module" / "vcan").is_dir():
        return True, "the vcan module is loaded (or built in)"
    rc, out = run_cmd(["modprobe", "--dry-run", "vcan"])  # reads modules.dep only, loads nothing
    if rc != 0:
        return False, f"the kernel has no vcan module ({out or f'modprobe --dry-run vcan: exit {rc}'})"
    return True, "the vcan module can be loaded (modprobe vcan)"


def ensure_native_vcan(
    channel: str = "vcan0",
    *,
    probe: Callable[[str], tuple[bool, str]] = native_vcan,
    is_root: bool | None = None,
    run_cmd: Callable[[Sequence[str]], tuple[int, str]] = _run_quiet,
    sysfs: Path = Path("/sys"),
) -> tuple[bool, str]:
    """A usable native ``channel``: there already, or created if we are root and the kernel has vcan.

    Never raises, and touches the system only where creating the channel can work: if
    ``probe`` (default :func:`native_vcan`) says it is usable, that is the answer. Otherwise, and only
    as root (``is_root``, default: effective uid 0), and only if the ``vcan`` module is
    loaded, built in, or found by ``modprobe --dry-run``, it runs ``modprobe vcan`` (and
    ``modprobe can-raw``) unless loaded, ``ip link add dev CHANNEL type vcan`` unless the
    interface exists, and ``ip link set up CHANNEL``, then probes again. The reason says
    what was found or done, or why it was not tried or what failed. ``run_cmd`` runs a
    command and returns (exit code, last output line); ``sysfs`` is where ``/sys`` is.
    Both are parameters so that tests can decide without touching the system.
    """
    ok, why = probe(channel)
    if ok:
        return True, why
    root = os.geteuid() == 0 if is_root is None else is_root
    if not root:
        return False, f"{why}; not root, so {channel} was not created"
    have, module_why = vcan_module(run_cmd=run_cmd, sysfs=sysfs)
    if not have:
        return False, f"{why}; {module_why}"
    modules = sysfs / "module"
    steps: list[list[str]] = []
    if not (modules / "vcan").is_dir():
        steps.append(["modprobe", "vcan"])
    if not (modules / "can_raw").is_dir():
        steps.append(["modprobe", "can-raw"])
    if not (sysfs / "class" / "net" / channel).exists():
        steps.append(["ip", "link", "add", "dev", channel, "type", "vcan"])
    steps.append(["ip", "link", "set", "up", channel])
    for step in steps:
        rc, out = run_cmd(step)
        if rc != 0:
            return False, f"{why}; as root, `{shlex.join(step)}` failed (exit {rc}: {out})"
    ok, after = probe(channel)
    done = "; ".join(shlex.join(step) for step in steps)
    if ok:
        return True, f"{after}, set up here as root ({done})"
    return False, f"{why}; as root ran `{done}`, but still: {after}"


def find_qemu() -> str:
    """The qemu binary; VmError saying how to install it if it is missing."""
    path = shutil.which(QEMU)
    if path is None:
        raise VmError(f"{QEMU} not found: apt-get install --no-install-recommends {HOST_PACKAGES}")
    return path


def vm_unavailable(vm_dir: Path = DEFAULT_DIR) -> str | None:
    """None if the VM can run here, else a short reason why not (the fix is :func:`find_qemu`'s and "
    ":func:`load_prepared`'s)."""
    if shutil.which(QEMU) is None:
        return f"{QEMU} is not installed"
    try:
        load_prepared(vm_dir)
    except VmError:
        return f"the VM is not prepared in {vm_dir}"
    return None


# --------------------------------------------------------------------------- run


_ANSI = re.compile(r"\x1b(?:\[[0-?]*[ -/]*[@-~]|[@-~])")  # CSI sequences and two-byte escapes (SeaBIOS)


@dataclass
class RunResult:
    """What one VM run gave. ``returncode`` is None if the command did not finish."""

    returncode: int | None
    output: bytes = b""  # the command's console output (stdout and stderr together)
    console: str = ""  # the whole serial console (kernel, init, command), for diagnostics
    boot_s: float | None = None  # qemu start to the begin marker (kernel, modules, mounts)
    command_s: float | None = None  # begin marker to end marker
    total_s: float = 0.0
    timed_out: bool = False
    failure: str | None = None  # why there is no exit code
    warm: str = ""  # what the host did for the guest's numba cache before the boot (warm_numba_cache)

    def console_tail(self, lines: int = 60) -> str:
        """The last ``lines`` lines of the console, without terminal control sequences."""
        text = _ANSI.sub("", self.console).replace("\r\n", "\n")
        return "\n".join(line for line in text.splitlines()[-lines:])


def guest_numba_cache(workdir: Path, vm_dir: Path = DEFAULT_DIR) -> str:
    """Where the guest's numba keeps its compiled kernels: ``VM_DIR/numba-cache`` when the VM
    folder lies in the (writable) work folder, so that it outlives the boot, else the guest's
    tmpfs. Never the sources' ``__pycache__``: those are the host's, shared writable over 9p,
    and a guest writing its own entries (compiled for the emulated CPU) into an index the host
    reads at the same time gave the host an empty index (``EOFError`` in numba's cache load,
    seen once with ``make test-vcan`` beside the host suite)."""
    try:
        Path(vm_dir).resolve().relative_to(Path(workdir).resolve())
    except ValueError:
        return "/tmp/.cache/numba"
    return str(Path(vm_dir).resolve() / "numba-cache")


#: numba's CPU model in the guest: the x86-64 baseline (SSE2), so that the kernels
#: :func:`warm_numba_cache` compiles on the host run in the emulator, and the guest finds them in
#: its cache (numba keys its cache by CPU name and features) instead of compiling them on the
#: emulated CPU: about 70 s for the plant's kernels in a fresh cache, at the start of the first
#: HIL test. Not LLVM's "generic" model: its code replayed a 60 s drive natively in 6.5 s against
#: 4.7 s for "x86-64" and 4.5-4.8 s for the host's own CPU (2026-12-25).
GUEST_NUMBA_CPU = "x86-64"

#: What the host runs to fill the guest's numba cache: a few ticks of a plant session, which
#: compile every kernel of ``plant_sim``, and an ECU built, which compiles every kernel of
#: ``ecu_fdi`` (each module warms its kernels for the types the ECU passes, at construction).
WARM_SCENARIO = PROJECT_ROOT / "scenarios" / "short.toml"
_WARM_CODE = (
    "import sys\n"
    "from plant_sim.runner import PlantSession\n"
    "from plant_sim.scenario import load_scenario\n"
    "session = PlantSession(load_scenario(sys.argv[1]))\n"
    "while not session.done and session.t < 0.05:\n"
    "    session.advance()\n"
    "from ecu_fdi.core.ecu import Ecu\n"
    "Ecu()\n"
)


def warm_numba_cache(env: Mapping[str, str], workdir: Path = PROJECT_ROOT, python: str | None = None) -> str:
    """Compile the plant's numba kernels on the host into the guest's cache, for the guest's CPU.

    Done before a boot when the guest's cache (``env``'s NUMBA_CACHE_DIR) outlives the boot
    and numba targets :data:`GUEST_NUMBA_CPU` there; a cache that is full already costs the
    host about 2 s of imports. Nothing here can fail a run: without the venv, numba or the
    scenario the guest compiles for itself, as before. Returns what it did, for ``-v``."""
    cache = env.get("NUMBA_CACHE_DIR", "")
    if env.get("NUMBA_CPU_NAME") != GUEST_NUMBA_CPU or not cache or not Path(cache).is_relative_to(workdir.resolve()):
        return "guest numba cache not shared: the guest compiles its kernels"
    if python is None:
        venv_python = workdir / ".venv" / "bin" / "python"
        python = str(venv_python) if venv_python.is_file() else sys.executable
    if not WARM_SCENARIO.is_file():
        return f"no {WARM_SCENARIO}: the guest compiles its kernels"
    host = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    warm_env = {**host, "NUMBA_CPU_NAME": GUEST_NUMBA_CPU, "NUMBA_CACHE_DIR": cache}
    start = time.monotonic()
    try:
        proc = subprocess.run(
            [python, "-c", _WARM_CODE, str(WARM_SCENARIO)],
            cwd=workdir,
            env=warm_env,
            capture_output=True,
            text=True,
            timeout=600,
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"could not compile the guest's kernels on the host ({exc}): the guest compiles them"
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        return f"could not compile the guest's kernels on the host ({last}): the guest compiles them"
    return f"the guest's numba kernels are in {cache} ({time.monotonic() - start:.1f} s on the host)"


def guest_environment(
    host_env: Mapping[str, str] | None = None,
    workdir: Path = PROJECT_ROOT,
    extra: Mapping[str, str] | None = None,
    vm_dir: Path = DEFAULT_DIR,
) -> dict[str, str]:
    """The guest command's environment: the host's essentials, the venv on PATH, ``FDI_VCAN_VM=1``.

    PATH gets the bin folder of the running venv (if this runs in one) and of
    ``WORKDIR/.venv`` (if it exists) in front, unless they are on it already. Caches go to
    the guest's tmpfs, since the host root (and so HOME) is read-only there; numba's to
    :func:`guest_numba_cache`.
    """
    host_env = os.environ if host_env is None else host_env
    env = {k: host_env[k] for k in FORWARDED_ENV if k in host_env}
    path = env.get("PATH", "/usr/local/bin:/usr/bin:/bin:/usr/local/sbin:/usr/sbin:/sbin").split(os.pathsep)
    venv_bins = []
    if sys.prefix != sys.base_prefix:
        venv_bins.append(str(Path(sys.prefix) / "bin"))
    if (workdir / ".venv" / "bin").is_dir():
        venv_bins.append(str(workdir / ".venv" / "bin"))
    for vbin in reversed(venv_bins):
        if vbin not in path:
            path.insert(0, vbin)
    env["PATH"] = os.pathsep.join(path)
    env.setdefault("HOME", "/root")
    env.setdefault("LANG", "C.UTF-8")
    env.setdefault("TERM", "dumb")
    env["XDG_CACHE_HOME"] = "/tmp/.cache"
    env["MPLCONFIGDIR"] = "/tmp/.matplotlib"
    env["PYTHONUNBUFFERED"] = "1"
    # the ECU's kernels run compiled in the emulator too, from the cache the host fills for the
    # guest's CPU (warm_numba_cache), loaded while the ECU is built, before its schedule starts;
    # their Python twins (the same frames, ecu_fdi/core/jit.py) cost about 1.5 ms a tick natively,
    # some 25 ms in the emulator. ECU_FDI_NO_JIT=1 on the host runs the twins there as well
    env["ECU_FDI_NO_JIT"] = host_env.get("ECU_FDI_NO_JIT", "0")
    env["NUMBA_CACHE_DIR"] = guest_numba_cache(workdir, vm_dir)
    env["NUMBA_CPU_NAME"] = GUEST_NUMBA_CPU  # the host compiles them for it: warm_numba_cache
    env[MARKER_ENV] = "1"
    env.update(extra or {})
    return env


def _virtfs(path: Path, tag: str, readonly: bool) -> list[str]:
    spec = f"local,path={str(path).replace(',', ',,')},mount_tag={tag},security_model=none,multidevs=remap"
    return ["-virtfs", spec + (",readonly=on" if readonly else "")]


def qemu_command(prepared: Prepared, job_dir: Path, writable: Sequence[Path], qemu: str | None = None) -> list[str]:
    """The qemu line: TCG, 2 CPUs, 2 GiB, serial console on stdio, no network, 9p shares."""
    cmd = [
        qemu or find_qemu(),
        # one TCG thread per vCPU: the plant and the ECU of the HIL tests really run in
        # parallel. With one thread for both vCPUs, qemu switches vCPU only every 100 ms, so
        # a process woken on the other one waited that long: at --time-scale 10 the plant
        # missed 74 deadlines (max 185 ms late) and the ECU overran; multi-threaded: 11 and 0,
        # imports no slower. max: SSE4.2/AVX for numpy
        "-accel",
        "tcg,thread=multi",
        "-cpu",
        "max",
        "-m",
        "2048",
        "-smp",
        "2",
        "-nographic",
        "-no-reboot",
        "-net",
        "none",
        "-kernel",
        str(prepared.vmlinuz),
        "-initrd",
        str(prepared.initrd),
        "-append",
        "console=ttyS0 quiet panic=-1",
    ]
    cmd += _virtfs(Path("/"), "hostroot", readonly=True)
    cmd += _virtfs(job_dir, "job", readonly=False)
    for i, path in enumerate(writable):
        cmd += _virtfs(path, f"rw{i}", readonly=False)
    return cmd


def _job_script(argv: Sequence[str], cwd: Path, env: Mapping[str, str]) -> str:
    assigns = " ".join(shlex.quote(f"{k}={v}") for k, v in env.items())
    return (
        "# job of tools/vcan_vm.py run: runs in the chroot, under the host's /bin/sh\n"
        f"cd {shlex.quote(str(cwd))} || exit 126\n"
        f"exec env -i {assigns} {shlex.join(argv)}\n"
    )


def _die_with_parent() -> None:  # runs in the qemu child before exec
    try:
        import ctypes

        ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG: no orphaned qemu
    except Exception:  # noqa: BLE001 - best effort; the timeout still applies
        pass


class _ConsoleSplitter:
    """Splits the serial console into boot noise and the command's output (between markers)."""

    def __init__(self, token: str, sink: Callable[[bytes], None]) -> None:
        self.begin = f"@@vcan-vm:{token}:begin@@".encode()
        self.end_prefix = f"@@vcan-vm:{token}:end:".encode()
        self.sink = sink
        self.console = bytearray()
        self.output = bytearray()
        self.state = "boot"  # boot -> command -> done
        self.end_code: int | None = None
        self.begin_at: float | None = None
        self.end_at: float | None = None
        self._pending = b""

    def feed(self, chunk: bytes) -> None:
        self.console += chunk
        data = self._pending + chunk
        self._pending = b""
        while data:
            if self.state == "boot":
                at = data.find(self.begin + b"\n")
                if at < 0:
                    self._pending = data[-(len(self.begin) + 1) :]
                    return
                self.state, self.begin_at = "command", time.monotonic()
                data = data[at + len(self.begin) + 1 :]
            elif self.state == "command":
                at = data.find(self.end_prefix)
                if at >= 0:
                    nl = data.find(b"\n", at)
                    if nl < 0:
                        self._emit(data[:at])
                        self._pending = data[at:]
                        return
                    self._emit(data[:at])
                    code = data[at + len(self.end_prefix) : nl].rstrip(b"@\r")
                    self.end_code = int(code) if code.isdigit() else None
                    self.state, self.end_at = "done", time.monotonic()
                    return
                # hold back a tail that may be the start of the end marker
                keep = 0
                for n in range(min(len(self.end_prefix), len(data)), 0, -1):
                    if self.end_prefix.startswith(data[-n:]):
                        keep = n
                        break
                self._emit(data[: len(data) - keep])
                self._pending = data[len(data) - keep :]
                return
            else:
                return

    def _emit(self, data: bytes) -> None:
        if data:
            self.output += data
            self.sink(data)


def run(
    argv: Sequence[str],
    *,
    vm_dir: Path = DEFAULT_DIR,
    workdir: Path = PROJECT_ROOT,
    cwd: Path | None = None,
    env: Mapping[str, str] | None = None,
    writable: Sequence[Path] = (),
    timeout: float = 600.0,
    output: BinaryIO | None = None,
    console: BinaryIO | None = None,
) -> RunResult:
    """Boot the VM, run ``argv`` in the chroot with ``vcan0`` up, and return its result.

    ``workdir`` and every ``writable`` folder are shared read-write at their own path;
    everything else of the host is read-only. The command runs in ``cwd`` (default: the
    host's working directory if it is inside ``workdir``, else ``workdir``) with ``env``
    (default :func:`guest_environment`). Its output is streamed to ``output`` as it comes;
    ``console`` (if given) receives the whole raw console. After ``timeout`` seconds qemu
    is killed and the result has ``timed_out``. Raises VmError if qemu or the prepared
    kernel is missing; a VM that fails to boot gives a result with ``failure`` set.
    """
    if not argv:
        raise VmError("no command given: vcan_vm.py run -- CMD ARGS...")
    qemu = find_qemu()
    prepared = load_prepared(vm_dir)
    workdir = workdir.resolve()
    if cwd is None:
        here = Path.cwd().resolve()
        cwd = here if here == workdir or workdir in here.parents else workdir
    shares = [workdir, *(Path(p).resolve() for p in writable)]
    for path in shares:
        if not path.is_dir():
            raise VmError(f"shared folder {path}: not a directory")
        if "\n" in str(path):
            raise VmError(f"shared folder {path!r}: a newline in the path is not supported")
    env = guest_environment(workdir=workdir, vm_dir=vm_dir) if env is None else dict(env)
    warmed = warm_numba_cache(env, workdir)
    token = secrets.token_hex(8)
    start = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="vcan-vm-job-") as job_name:
        job_dir = Path(job_name)
        (job_dir / "token").write_text(token + "\n")
        (job_dir / "mounts").write_text("".join(f"rw{i} {p}\n" for i, p in enumerate(shares)))
        (job_dir / "job.sh").write_text(_job_script(argv, cwd, env))
        cmd = qemu_command(prepared, job_dir, shares, qemu)

        def sink(data: bytes) -> None:
            if output is not None:
                output.write(data)
                output.flush()

        splitter = _ConsoleSplitter(token, sink)
        result = RunResult(returncode=None, warm=warmed)
        proc = subprocess.Popen(
            cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, preexec_fn=_die_with_parent
        )
        console_closed = False  # qemu closed the console: it is powering off
        try:
            assert proc.stdout is not None
            fd = proc.stdout.fileno()
            while True:
                left = start + timeout - time.monotonic()
                if left <= 0:
                    result.timed_out = True
                    break
                ready, _, _ = select.select([fd], [], [], min(left, 1.0))
                if not ready:
                    continue
                chunk = os.read(fd, 65536)
                if not chunk:
                    console_closed = True
                    break
                splitter.feed(chunk)
                if console is not None:
                    console.write(chunk)
                    console.flush()
        finally:
            # after a timeout, an error or Ctrl-C: kill at once; else let qemu exit by itself
            if proc.poll() is None and console_closed:
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    pass
            if proc.poll() is None:
                proc.kill()
            proc.wait()
            proc.stdout.close()
        rc_file = job_dir / "rc"
        rc_text = rc_file.read_text().strip() if rc_file.is_file() else ""
    result.total_s = time.monotonic() - start
    result.console = splitter.console.decode(errors="replace")
    result.output = bytes(splitter.output)
    if splitter.begin_at is not None:
        result.boot_s = splitter.begin_at - start
        result.command_s = (splitter.end_at or time.monotonic()) - splitter.begin_at
    if rc_text.isdigit():
        result.returncode = int(rc_text)
    elif result.timed_out:
        result.failure = f"timed out after {timeout:g} s ({'in the command' if splitter.begin_at else 'while booting'})"
    elif splitter.begin_at is None:
        m = re.search(r"vcan-vm init: error: (.*)", result.console)
        why = m.group(1).strip() if m else f"qemu exited with {proc.returncode} before the command started"
        result.failure = f"the VM failed to boot: {why}"
    else:
        result.failure = f"the VM ended without the command's exit code (qemu exit {proc.returncode})"
    return result


# --------------------------------------------------------------------------- status


def status_lines(vm_dir: Path = DEFAULT_DIR, channel: str = "vcan0") -> list[str]:
    """What ``status`` prints: native vcan, qemu, prepared VM, and what the vcan tests will do."""
    ok, why = native_vcan(channel)
    lines = [f"native SocketCAN {channel}: {'yes' if ok else 'no (' + why + ')'}"]
    if not ok and os.geteuid() == 0:
        have, module_why = vcan_module()
        lines.append(
            f"  as root: {module_why}"
            + (f", so tools/with-vcan and the vcan tests will create {channel} (ensure_native_vcan)" if have else "")
        )
    if os.environ.get(MARKER_ENV) == "1":
        lines.append(f"running inside the vcan VM ({MARKER_ENV}=1)")
    qemu = shutil.which(QEMU)
    lines.append(f"qemu: {qemu or 'not found (apt-get install qemu-system-x86)'}")
    try:
        prepared = load_prepared(vm_dir)
        lines.append(f"VM: prepared in {vm_dir} ({prepared.kernel_package}, {prepared.initrd.name})")
        vm_ok = qemu is not None
    except VmError as exc:
        lines.append(f"VM: {exc}")
        vm_ok = False
    if ok:
        lines.append(f"vcan tests: run natively on {channel}")
        lines.append(f"tools/with-vcan CMD: runs CMD natively on {channel}")
    elif vm_ok and os.environ.get(MARKER_ENV) != "1":
        lines.append("vcan tests: run inside the emulated kernel (one VM boot per pytest session)")
        lines.append(f"tools/with-vcan CMD: runs CMD inside the emulated kernel, with {channel} up (one VM boot)")
    else:
        lines.append(
            "vcan tests: skipped; to enable them run `python3 tools/vcan_vm.py prepare` "
            f"(needs apt packages {HOST_PACKAGES}) or create {channel} with "
            f"`ip link add dev {channel} type vcan && ip link set up {channel}`"
        )
        lines.append(f"tools/with-vcan CMD: refuses (no {channel} to be had), with the same advice")
    return lines


# --------------------------------------------------------------------------- CLI


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vcan_vm.py",
        description="\n\n".join(__doc__.split("\n\n")[:3]) + "\n\n" + __doc__.split("\n\n")[-1],
        epilog=(
            "examples:\n"
            "  python3 tools/vcan_vm.py prepare\n"
            "  python3 tools/vcan_vm.py run -- ip -details link show vcan0\n"
            "  python3 tools/vcan_vm.py run --timeout 300 -- .venv/bin/python -m pytest -m vcan\n"
            "  python3 tools/vcan_vm.py status\n\n"
            f"exit codes: run exits with CMD's code; {EXIT_TOOL_ERROR} = tool error (missing qemu or kernel,\n"
            f"VM failed to boot), {EXIT_TIMEOUT} = timed out."
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    sub = parser.add_subparsers(dest="command", required=True, metavar="{prepare,run,status}")

    def with_dir(p: argparse.ArgumentParser) -> None:
        p.add_argument("--dir", type=Path, default=DEFAULT_DIR, help=f"VM folder (default: {DEFAULT_DIR})")

    p = sub.add_parser(
        "prepare",
        help="download the kernel, build the initramfs (cached)",
        description="Download the current Debian kernel (apt-get download), unpack it into a scratch "
        "folder (dpkg -x, never installed) and build the initramfs. Does nothing if it is up to date.",
    )
    with_dir(p)
    p.add_argument("--kernel-package", help="kernel image package (default: the one linux-image-amd64 depends on)")
    p.add_argument("--force", action="store_true", help="rebuild even if up to date")

    p = sub.add_parser(
        "run",
        help="boot the VM and run a command with vcan0 up",
        description="Boot the VM, bring vcan0 up, run CMD in a chroot of the host root (read-only) with "
        "the project folder writable, stream its output and exit with its exit code.",
    )
    with_dir(p)
    p.add_argument(
        "--timeout", type=float, default=600.0, metavar="S", help="kill the VM after S seconds (default 600)"
    )
    p.add_argument(
        "--workdir", type=Path, default=PROJECT_ROOT, help=f"folder shared writable (default: {PROJECT_ROOT})"
    )
    p.add_argument(
        "--share-rw",
        type=Path,
        action="append",
        default=[],
        metavar="DIR",
        help="another folder to share writable (repeatable)",
    )
    p.add_argument(
        "--env", action="append", default=[], metavar="NAME=VALUE", help="set a variable for CMD (repeatable)"
    )
    p.add_argument("-v", "--verbose", action="store_true", help="show the boot console on stderr, and timings")
    p.add_argument("cmd", nargs=argparse.REMAINDER, metavar="-- CMD ARGS", help="the command to run in the guest")

    p = sub.add_parser("status", help="say what this machine has and what the vcan tests will do")
    with_dir(p)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "prepare":
            args.dir.mkdir(parents=True, exist_ok=True)
            prepare(args.dir.resolve(), args.kernel_package, args.force)
            return 0
        if args.command == "status":
            print("\n".join(status_lines(args.dir.resolve())))
            return 0
        cmd = args.cmd[1:] if args.cmd[:1] == ["--"] else args.cmd
        extra = {}
        for item in args.env:
            name, sep, value = item.partition("=")
            if not sep or not name:
                raise VmError(f"--env {item!r}: expected NAME=VALUE")
            extra[name] = value
        workdir = args.workdir.resolve()
        result = run(
            cmd,
            vm_dir=args.dir.resolve(),
            workdir=workdir,
            env=guest_environment(workdir=workdir, extra=extra, vm_dir=args.dir.resolve()),
            writable=args.share_rw,
            timeout=args.timeout,
            output=sys.stdout.buffer,
            console=sys.stderr.buffer if args.verbose else None,
        )
        if args.verbose:
            _log(result.warm)
            _log(
                f"boot {result.boot_s or float('nan'):.1f} s, command {result.command_s or float('nan'):.1f} s, "
                f"total {result.total_s:.1f} s"
            )
        if result.returncode is not None:
            return result.returncode
        print(f"error: {result.failure}\n--- VM console (last lines) ---\n{result.console_tail()}", file=sys.stderr)
        return EXIT_TIMEOUT if result.timed_out else EXIT_TOOL_ERROR
    except VmError as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_TOOL_ERROR
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
