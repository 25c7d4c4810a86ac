"""The gate of the ``vcan`` tests: native SocketCAN, else the emulated kernel, else skip.

Tests marked ``@pytest.mark.vcan`` need a real Linux SocketCAN ``vcan0``. Where they run
is decided once per session (:func:`decide`), from what the machine has:

``native``
    ``AF_CAN`` works and ``vcan0`` is up (a developer's Linux box, a Raspberry Pi, a CI
    runner with vcan modules, or the guest of ``tools/vcan_vm.py`` itself), or we are root
    on a kernel with the vcan module and ``vcan0`` could be created
    (``vcan_vm.ensure_native_vcan``: ``modprobe vcan``, ``ip link add dev vcan0 type vcan``,
    ``ip link set up vcan0``; never tried otherwise, and a failure only gives the reason):
    the tests run here, as any other test.
``vm``
    the kernel has no CAN, but qemu and the VM prepared by ``tools/vcan_vm.py prepare``
    are there: at the first vcan test the VM boots once and runs
    ``python -m pytest -m vcan <the selected vcan node ids>`` in the emulated kernel, with
    ``--vcan-report`` so that the guest writes each test report as a JSON line (pytest's
    own ``pytest_report_to_serializable``, as pytest-xdist does). Each host-side vcan
    item is then reported with its guest reports, unchanged: pass, fail with the guest's
    traceback and captured output, or skip with the guest's reason. The same test
    functions, really run on vcan0 in the guest; the host runs none of their fixtures.
    A VM that fails to boot, times out (``--vcan-timeout``) or leaves no report makes
    those tests fail with the VM's console output; the other tests are not affected.
``broken``
    inside the VM (``FDI_VCAN_VM=1``) but without a working vcan0: the tests fail
    (never a nested VM, never a silent skip).
``skip``
    none of that: the tests are skipped with a reason that says how to enable them
    (with ``--vcan-required``, as CI runs, they fail instead).

``make test-vcan`` runs just them through this gate (``pytest -m vcan --vcan-required``), so
the emulated kernel collects only their node ids, not every test module. The gate uses the
same machinery as ``tools/with-vcan``: the same native probe and creation
(``ensure_native_vcan``), the same VM folder (``.vcan-vm``, or ``$FDI_VCAN_VM_DIR``) and
the same VM runner (``vcan_vm.run``). Under ``tools/with-vcan`` in the emulated kernel,
the gate finds a native ``vcan0`` and runs the tests in place. The VM tool is a
standalone script (standard library only); it is loaded from its path.
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
import tempfile
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Literal

import pytest
from _pytest.reports import CollectReport, TestReport

ROOT = Path(__file__).resolve().parent.parent
VM_TOOL = ROOT / "tools" / "vcan_vm.py"
MARK = "vcan"
CHANNEL = "vcan0"
DEFAULT_TIMEOUT_S = 3000.0  # the vcan set: 17-26.5 min alone in the emulated kernel (2026-12-25), more beside
CONSOLE_LINES = 80  # of the VM console shown with a failure

Mode = Literal["native", "vm", "broken", "skip"]


def load_vm_tool() -> ModuleType:
    """``tools/vcan_vm.py`` as a module (it is a script, not part of a package)."""
    name = "vcan_vm"
    module = sys.modules.get(name)
    if module is not None and Path(getattr(module, "__file__", "")).resolve() == VM_TOOL:
        return module
    spec = importlib.util.spec_from_file_location(name, VM_TOOL)
    assert spec is not None and spec.loader is not None, VM_TOOL
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses of the module look themselves up here
    spec.loader.exec_module(module)
    return module


def enable_hint(vm: ModuleType) -> str:
    return (
        f"no SocketCAN {CHANNEL} here: run `python3 tools/vcan_vm.py prepare` (needs apt packages "
        f"{vm.HOST_PACKAGES}) or create {CHANNEL} with "
        f"`ip link add dev {CHANNEL} type vcan && ip link set up {CHANNEL}`"
    )


@dataclass(frozen=True)
class Decision:
    """Where the vcan tests run, and why."""

    mode: Mode
    reason: str


def decide(native: tuple[bool, str], in_vm: bool, vm_unavailable: str | None, hint: str) -> Decision:
    """The gate's choice from what the machine has (pure; see the module docstring)."""
    ok, why = native
    if ok:
        return Decision("native", why)
    if in_vm:
        return Decision(
            "broken", f"inside the vcan VM there is no usable {CHANNEL} ({why}): its init failed to set it up"
        )
    if vm_unavailable is None:
        return Decision("vm", f"{why}; running them in the emulated kernel of tools/vcan_vm.py")
    return Decision("skip", f"{hint} ({why}; {vm_unavailable})")


@dataclass
class Batch:
    """The result of the one guest run of a session."""

    reports: dict[str, list[TestReport]] = field(default_factory=dict)
    collect_errors: list[CollectReport] = field(default_factory=list)
    failure: str | None = None  # why some items may have no reports
    returncode: int | None = None
    boot_s: float | None = None
    command_s: float | None = None
    warm: str = ""  # what the host did for the guest's numba cache (vcan_vm.warm_numba_cache)
    total_s: float = 0.0
    kernel: str = ""
    console_tail: str = ""
    output_tail: str = ""


def add_options(parser: pytest.Parser) -> None:
    group = parser.getgroup("vcan", "SocketCAN vcan0 tests (see tests/vcan_gate.py)")
    group.addoption(
        "--vcan-timeout",
        type=float,
        default=DEFAULT_TIMEOUT_S,
        metavar="S",
        help=f"kill the vcan VM after S seconds (default {DEFAULT_TIMEOUT_S:g})",
    )
    group.addoption(
        "--vcan-required",
        action="store_true",
        help="fail the vcan tests instead of skipping them where vcan0 cannot be had (CI)",
    )
    group.addoption(
        "--vcan-beside",
        action="store_true",
        help="in the emulated kernel, run the VM beside the host's tests from the start of the session "
        "(the vcan tests reported last), instead of booting it at the first vcan test; needs spare cores",
    )
    group.addoption(
        "--vcan-report",
        metavar="PATH",
        default=None,
        help="(used by the gate in the VM) write each test report as a JSON line to PATH",
    )


class ReportWriter:
    """Guest side: every test report (and failed collection) as one JSON line."""

    def __init__(self, config: pytest.Config, path: Path) -> None:
        self.config = config
        self.fh = open(path, "w", encoding="utf-8")

    def _write(self, report: TestReport | CollectReport) -> None:
        data = self.config.hook.pytest_report_to_serializable(config=self.config, report=report)
        self.fh.write(json.dumps(data) + "\n")
        self.fh.flush()

    def pytest_runtest_logreport(self, report: TestReport) -> None:
        self._write(report)

    def pytest_collectreport(self, report: CollectReport) -> None:
        if report.failed:
            self._write(report)

    def pytest_unconfigure(self) -> None:
        self.fh.close()


class Progress:
    """Host side, while the VM runs: a line per vcan test the guest has finished.

    The guest's :class:`ReportWriter` appends each report to a file in a folder shared
    writable with the host; :meth:`poll` reads what was added since the last call (whole lines
    only: the guest may be mid-write) and says, for each test whose call phase ended (or whose
    setup did not pass), its outcome and how long it took. Run as a thread (:meth:`start`)
    in the serial layout, so that a 12-minute VM run is not 12 silent minutes."""

    def __init__(self, path: Path, total: int, say, interval_s: float = 2.0) -> None:  # noqa: ANN001
        self.path, self.total, self.say, self.interval_s = path, total, say, interval_s
        self.done = 0
        self._offset = 0
        self._start = time.monotonic()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def poll(self) -> None:
        try:
            with open(self.path, "rb") as fh:
                fh.seek(self._offset)
                chunk = fh.read()
        except OSError:
            return  # not created yet (the guest is booting)
        complete = chunk[: chunk.rfind(b"\n") + 1]
        self._offset += len(complete)
        for line in complete.splitlines():
            try:
                data = json.loads(line)
            except ValueError:
                continue
            if data.get("$report_type") != "TestReport":
                continue
            when, outcome = data.get("when"), data.get("outcome")
            if when == "call" or (when == "setup" and outcome != "passed"):
                self.done += 1
                took, since = float(data.get("duration") or 0.0), time.monotonic() - self._start
                self.say(
                    f"vcan: {self.done}/{self.total} {data.get('nodeid')} {outcome} "
                    f"({took:.0f} s; {since:.0f} s into the VM run)"
                )

    def start(self) -> None:
        def watch() -> None:
            while not self._stop.wait(self.interval_s):
                self.poll()

        self._thread = threading.Thread(target=watch, name="vcan-progress", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.poll()


class VcanGate:
    """Host side: decides the mode, skips, fails or relays the vcan items."""

    def __init__(self, config: pytest.Config) -> None:
        self.config = config
        self.vm = load_vm_tool()
        self.vm_dir: Path = self.vm.DEFAULT_DIR
        self.decision = decide(
            self.vm.ensure_native_vcan(CHANNEL),
            os.environ.get(self.vm.MARKER_ENV) == "1",
            self.vm.vm_unavailable(self.vm_dir),
            enable_hint(self.vm),
        )
        if self.decision.mode == "skip" and config.getoption("vcan_required"):
            self.decision = Decision("broken", f"--vcan-required, but {self.decision.reason}")
        self.vm_items: list[pytest.Item] = []
        self.batch: Batch | None = None
        self._thread: threading.Thread | None = None  # the VM run beside the host's tests
        self._started = 0.0  # when the VM run was announced (monotonic)
        self._details_shown_by: str | None = None

    # ------------------------------------------------------------------ hooks
    def pytest_report_header(self) -> str:
        return f"vcan: {self.decision.mode} ({self.decision.reason})"

    @pytest.hookimpl(trylast=True)  # after -m / -k have deselected
    def pytest_collection_modifyitems(self, items: list[pytest.Item]) -> None:
        vcan_items = [item for item in items if item.get_closest_marker(MARK) is not None]
        if self.decision.mode == "skip":
            for item in vcan_items:
                item.add_marker(pytest.mark.skip(reason=self.decision.reason))
        elif self.decision.mode == "vm":
            self.vm_items = vcan_items
            if vcan_items and self.config.getoption("vcan_beside"):
                # the host's tests first, the vcan items (relayed from the VM) last
                vcan = set(map(id, vcan_items))
                items[:] = [it for it in items if id(it) not in vcan] + vcan_items

    def pytest_collection_finish(self, session: pytest.Session) -> None:
        if self.decision.mode != "vm" or not self.vm_items or not self.config.getoption("vcan_beside"):
            return
        if self.config.getoption("collectonly"):
            return
        self._announce(beside=True)
        self._thread = threading.Thread(target=self._batch_in_thread, name="vcan-vm", daemon=True)
        self._thread.start()

    def _announce(self, beside: bool) -> None:
        tr = self.config.pluginmanager.get_plugin("terminalreporter")
        if tr is not None:
            how = ", beside the host's tests" if beside else ""
            n = len(self.vm_items)
            tr.write_line(f"vcan: booting the emulated kernel for {n} tests (tools/vcan_vm.py){how} ...")
        self._started = time.monotonic()

    def _batch_in_thread(self, progress: bool = False) -> None:
        try:
            self.batch = self._run_batch(progress)
        except Exception:  # noqa: BLE001 - a bug here must fail the vcan tests, not the session
            self.batch = Batch(failure=f"internal error of tests/vcan_gate.py:\n{traceback.format_exc()}")

    @pytest.hookimpl(tryfirst=True)
    def pytest_runtest_setup(self, item: pytest.Item) -> None:
        if self.decision.mode == "broken" and item.get_closest_marker(MARK) is not None:
            pytest.fail(self.decision.reason, pytrace=False)

    @pytest.hookimpl(tryfirst=True)
    def pytest_runtest_protocol(self, item: pytest.Item, nextitem: pytest.Item | None) -> bool | None:
        if self.decision.mode != "vm" or item.get_closest_marker(MARK) is None:
            return None
        if self._thread is not None:
            if self._thread.is_alive():
                tr = self.config.pluginmanager.get_plugin("terminalreporter")
                if tr is not None:
                    tr.write_line(
                        f"vcan: the host's tests are done; waiting for the VM "
                        f"({time.monotonic() - self._started:.0f} s since it started) ..."
                    )
            self._thread.join()
            self._thread = None
        elif self.batch is None:
            self._announce(beside=False)
            self._batch_in_thread(progress=True)  # the host waits: say what the guest has done
        ihook = item.ihook
        ihook.pytest_runtest_logstart(nodeid=item.nodeid, location=item.location)
        for report in self._reports_for(item):
            ihook.pytest_runtest_logreport(report=report)
        ihook.pytest_runtest_logfinish(nodeid=item.nodeid, location=item.location)
        # The host set up none of this item's fixtures, but host items before it in its module
        # may have set up the module's: tear down what the next item does not need, as pytest's
        # own protocol does after every item (else the next module's setup finds them still up).
        item.session._setupstate.teardown_exact(nextitem)
        return True

    def pytest_terminal_summary(self, terminalreporter) -> None:
        batch = self.batch
        if batch is None:
            return
        terminalreporter.section("vcan VM")

        def fmt(seconds: float | None) -> str:
            return "n/a" if seconds is None else f"{seconds:.1f} s"

        terminalreporter.write_line(
            f"{len(self.vm_items)} vcan tests sent to the emulated kernel {batch.kernel} (qemu TCG): "
            f"boot {fmt(batch.boot_s)}, guest pytest {fmt(batch.command_s)}, total {batch.total_s:.1f} s, "
            f"guest exit {batch.returncode}" + (f"; {batch.failure}" if batch.failure else "")
        )
        if batch.warm:
            terminalreporter.write_line(batch.warm)

    # ------------------------------------------------------------------ the guest run
    def _run_batch(self, progress: bool = False) -> Batch:
        """Boot the VM once, run every selected vcan item in it, and read back the reports
        (with ``progress``, a line per finished item as the guest reports it: :class:`Progress`)."""
        config = self.config
        rootdir = Path(config.rootpath)
        batch = Batch()
        with tempfile.TemporaryDirectory(prefix="vcan-gate-") as out_name:
            report_path = Path(out_name) / "reports.jsonl"
            # no cache (the host keeps its own); no plugin autoload (env below): scanning every
            # installed distribution over 9p and importing hypothesis took ~15 s in the guest
            argv = [
                sys.executable,
                "-m",
                "pytest",
                "-p",
                "no:cacheprovider",
                "-q",
                "--color=no",
                "-m",
                MARK,
                f"--rootdir={rootdir}",
                f"--vcan-report={report_path}",
            ]
            if config.inipath is not None:
                argv += ["-c", str(config.inipath)]
            argv += [item.nodeid for item in self.vm_items]
            try:
                batch.kernel = self.vm.load_prepared(self.vm_dir).kernel_version
                env = self.vm.guest_environment(
                    workdir=rootdir, extra={"PYTEST_DISABLE_PLUGIN_AUTOLOAD": "1"}, vm_dir=self.vm_dir
                )
                tr = config.pluginmanager.get_plugin("terminalreporter")
                watcher = Progress(report_path, len(self.vm_items), tr.write_line) if progress and tr else None
                if watcher is not None:
                    watcher.start()
                try:
                    result = self.vm.run(
                        argv,
                        vm_dir=self.vm_dir,
                        workdir=rootdir,
                        cwd=rootdir,
                        env=env,
                        writable=[Path(out_name)],
                        timeout=config.getoption("vcan_timeout"),
                    )
                finally:
                    if watcher is not None:
                        watcher.stop()
            except self.vm.VmError as exc:
                batch.failure = f"the vcan VM could not start: {exc}"
                return batch
            try:
                lines = report_path.read_text(encoding="utf-8").splitlines()
            except OSError:
                lines = []
        batch.returncode, batch.boot_s, batch.command_s, batch.total_s = (
            result.returncode,
            result.boot_s,
            result.command_s,
            result.total_s,
        )
        batch.console_tail = result.console_tail(CONSOLE_LINES)
        batch.output_tail = "\n".join(result.output.decode(errors="replace").splitlines()[-CONSOLE_LINES:])
        batch.failure = result.failure
        batch.warm = result.warm
        for line in lines:
            try:
                data = json.loads(line)
            except ValueError:
                continue  # a line cut off by a VM that died mid-write
            report = config.hook.pytest_report_from_serializable(config=config, data=data)
            if isinstance(report, TestReport | CollectReport) and isinstance(report.longrepr, list):
                report.longrepr = tuple(report.longrepr)  # a skip's (path, line, reason); JSON made it a list
            if isinstance(report, TestReport):
                report.sections.append(("vcan VM", f"ran on {CHANNEL} in the emulated kernel {batch.kernel}"))
                batch.reports.setdefault(report.nodeid, []).append(report)
            elif isinstance(report, CollectReport):
                batch.collect_errors.append(report)
        if batch.failure is None and result.returncode not in (0, 1):
            batch.failure = f"the guest pytest exited with {result.returncode}"
        return batch

    def _reports_for(self, item: pytest.Item) -> list[TestReport]:
        assert self.batch is not None
        reports = self.batch.reports.get(item.nodeid, [])
        if reports and reports[-1].when == "teardown":
            return reports
        return [*reports, *self._failure_reports(item, [r.when for r in reports])]

    def _failure_reports(self, item: pytest.Item, phases: list[str]) -> list[TestReport]:
        """Reports that complete the phases the guest did not report, failing with why."""
        batch = self.batch
        assert batch is not None
        why = batch.failure or "the guest reported nothing for this test"
        parts = [f"vcan: {why}" + (f" (the guest reported only its {'/'.join(phases)})" if phases else "")]
        if self._details_shown_by is None:  # the details once, with the first item that needs them
            self._details_shown_by = item.nodeid
            for rep in batch.collect_errors:
                parts.append(f"--- guest collection error in {rep.nodeid or '<session>'} ---\n{rep.longreprtext}")
            if batch.output_tail:
                parts.append(f"--- guest pytest output (last lines) ---\n{batch.output_tail}")
            parts.append(f"--- VM console (last {CONSOLE_LINES} lines) ---\n{batch.console_tail or '(empty)'}")
        else:
            parts.append(f"(the guest output and the VM console are shown with {self._details_shown_by})")
        now = time.time()
        keywords = {k: 1 for k in item.keywords}
        common = dict(nodeid=item.nodeid, location=item.location, keywords=keywords, start=now, stop=now)
        text = "\n\n".join(parts)
        if "call" in phases:  # the test itself was reported: the failure is its teardown's
            return [TestReport(outcome="failed", longrepr=text, when="teardown", **common)]
        out = [] if phases else [TestReport(outcome="passed", longrepr=None, when="setup", **common)]
        out.append(TestReport(outcome="failed", longrepr=text, when="call", **common))
        out.append(TestReport(outcome="passed", longrepr=None, when="teardown", **common))
        return out


def configure(config: pytest.Config) -> None:
    """Register the guest report writer (``--vcan-report``) and the gate."""
    report = config.getoption("vcan_report")
    if report:
        config.pluginmanager.register(ReportWriter(config, Path(report)), "vcan-report-writer")
    config.pluginmanager.register(VcanGate(config), "vcan-gate")
