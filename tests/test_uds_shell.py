"""The UDS server's shell (ecu_fdi/shell/uds.py) with a scripted transport: what goes out
when, for the 0x78 path, the suppress bit, a handler's defect and requests behind a reset."""

from __future__ import annotations

import threading
from types import SimpleNamespace

from ecu_fdi.core.dcm import Answer, Write
from ecu_fdi.shell.uds import UdsServer


class Transport:
    kind = "scripted"

    def __init__(self, batches):
        self.batches = list(batches)
        self.sent: list[bytes] = []

    def poll(self):
        return self.batches.pop(0) if self.batches else []

    def send(self, payload: bytes) -> None:
        self.sent.append(payload)

    def close(self) -> None:
        pass


class Dcm:
    """Answers from a table: request bytes -> Answer (or an exception to raise)."""

    def __init__(self, table):
        self.table = table
        self.seen: list[bytes] = []

    def after_tick(self, out) -> None:
        pass

    def handle(self, request, functional, t):
        self.seen.append(request)
        a = self.table[request]
        if isinstance(a, Exception):
            raise a
        return a


class Keeper:
    """Runs the writes' callback on another thread, as the NvM writer does."""

    def __init__(self):
        self.done = threading.Event()

    def submit(self, writes, on_done):
        def run():
            on_done(True, None)
            self.done.set()

        threading.Thread(target=run).start()


OUT = SimpleNamespace(t=1.0)


def test_a_durable_answer_goes_out_as_0x78_then_the_final_one_even_suppressed():
    keeper = Keeper()
    dcm = Dcm({b"\x14\xff\xff\xff": Answer(b"\x54", suppress=True, writes=(Write("dem", {}),))})
    t = Transport([[(False, b"\x14\xff\xff\xff")]])
    UdsServer(dcm, t, keeper).after_tick(OUT)
    assert keeper.done.wait(5)
    assert t.sent == [b"\x7f\x14\x78", b"\x54"]


def test_without_an_nvm_the_answer_comes_at_once_and_the_suppress_bit_holds():
    clear = Answer(b"\x54", writes=(Write("dem", {}),))
    dcm = Dcm({b"\x14\xff\xff\xff": clear, b"\x3e\x80": Answer(b"\x7e\x00", True)})
    t = Transport([[(False, b"\x14\xff\xff\xff"), (False, b"\x3e\x80")]])
    UdsServer(dcm, t, None).after_tick(OUT)
    assert t.sent == [b"\x54"]


def test_a_handlers_defect_is_answered_general_reject_and_counted():
    dcm = Dcm({b"\x22\xfd\x10": RuntimeError("boom"), b"\x3e\x00": Answer(b"\x7e\x00")})
    t = Transport([[(False, b"\x22\xfd\x10"), (False, b"\x3e\x00")]])
    server = UdsServer(dcm, t, None)
    server.after_tick(OUT)
    assert t.sent == [b"\x7f\x22\x10", b"\x7e\x00"] and server.internal_errors == 1


def test_requests_behind_a_reset_wait_for_the_restarted_ecu():
    dcm = Dcm({b"\x11\x01": Answer(b"\x51\x01", reset=True), b"\x3e\x00": Answer(b"\x7e\x00")})
    t = Transport([[(False, b"\x11\x01"), (False, b"\x3e\x00")]])
    server = UdsServer(dcm, t, None)
    server.after_tick(OUT)
    assert server.reset_requested and t.sent == [b"\x51\x01"] and dcm.seen == [b"\x11\x01"]
    server.reset_requested = False
    server.after_tick(OUT)  # the restarted ECU's first tick
    assert t.sent == [b"\x51\x01", b"\x7e\x00"]
