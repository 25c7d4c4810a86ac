"""Conformance of the UDS server, driven by udsoncan in strict mode (``tools/uds_conformance.py``).

Every service and subfunction of ``docs/uds.md`` and every NRC in its check order, on
both transports: can-isotp's user-space stack on a virtual bus here, and the kernel's
ISO-TP sockets on SocketCAN ``vcan0`` (the ``vcan`` gate: natively, or in the emulated
kernel). Each test prints the matrix (``pytest -s`` shows it) and asserts 100 %.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

TOOL = Path(__file__).resolve().parent.parent / "tools" / "uds_conformance.py"


def _tool():
    module = sys.modules.get("uds_conformance")
    if module is None:
        spec = importlib.util.spec_from_file_location("uds_conformance", TOOL)
        module = importlib.util.module_from_spec(spec)
        sys.modules["uds_conformance"] = module
        spec.loader.exec_module(module)
    return module


def _check(rows, transport: str) -> None:
    tool = _tool()
    print(tool.format_matrix(rows, transport))
    failed = [f"{r.service} [{r.request}]: expected {r.expected}, got {r.got}" for r in rows if not r.ok]
    assert not failed, "\n".join(failed)
    services = {r.request.split()[0] for r in rows if not r.request.startswith("<")}
    # every service of the contract was asked at least once
    assert {f"{s:02X}" for s in (0x10, 0x11, 0x14, 0x19, 0x22, 0x27, 0x2E, 0x31, 0x3E, 0x85)} <= services


def test_conformance_on_the_user_space_stack():
    _check(_tool().run("python", timeout=2.0), "python")


@pytest.mark.vcan
def test_conformance_on_kernel_isotp_over_vcan0():
    _check(_tool().run("kernel", timeout=5.0, channel="vcan0"), "kernel")
