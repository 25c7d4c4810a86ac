"""Shared pytest configuration: the gate of the ``vcan`` tests (see ``tests/vcan_gate.py``).

Tests marked ``@pytest.mark.vcan`` run natively where SocketCAN ``vcan0`` exists, else in
the emulated kernel of ``tools/vcan_vm.py`` where it is prepared, else they are skipped
with how to enable them.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

import ecu_fdi.contract  # noqa: F401  (before python-can: ecu_fdi/contract/lazymdf.py defers its MF4 support)


def _load_gate():
    # by path, so that it works whether or not tests/ is a package (import mode independent)
    path = Path(__file__).resolve().parent / "vcan_gate.py"
    module = sys.modules.get("vcan_gate")
    if module is not None and Path(module.__file__).resolve() == path:
        return module
    spec = importlib.util.spec_from_file_location("vcan_gate", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["vcan_gate"] = module
    spec.loader.exec_module(module)
    return module


vcan_gate = _load_gate()


def pytest_addoption(parser: pytest.Parser) -> None:
    vcan_gate.add_options(parser)


def pytest_configure(config: pytest.Config) -> None:
    vcan_gate.configure(config)
