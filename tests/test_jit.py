"""The compiled kernels (ecu_fdi/core/jit.py) give the numbers of their Python, bit for bit.

Each kernel is run compiled and as its own Python (numba keeps it as ``py_func``) on the
same seeded inputs, outputs compared with ``tobytes`` (so a NaN or a signed zero counts);
and the whole ECU without the compiler (``ECU_FDI_NO_JIT=1``, in a subprocess) sends the
golden frames of the damper-fault reference.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ecu_fdi.contract.names import CHANNELS
from ecu_fdi.core import jit
from ecu_fdi.core.sensor_monitor import OFFSET_DIRECTIONS, _bias_fit, _bias_step, _stuck_step

ROOT = Path(__file__).resolve().parent.parent
compiled = pytest.mark.skipif(
    jit.BACKEND != "numba", reason=f"kernels not compiled here ({jit.BACKEND}); pip install 'suspension-fdi[jit]'"
)


def _both(kernel, make_args, steps: int):
    """Run ``kernel`` compiled and as Python on two copies of the same state, step after step;
    returns the list of (compiled outputs, Python outputs) byte strings per step."""
    a, b = make_args(), make_args()
    out = []
    for k in range(steps):
        ra = kernel(*a(k))
        rb = kernel.py_func(*b(k))
        out.append(
            (
                [np.asarray(x).tobytes() for x in a(k, state=True)] + [repr(None if ra is None else bool(ra))],
                [np.asarray(x).tobytes() for x in b(k, state=True)] + [repr(None if rb is None else bool(rb))],
            )
        )
    return out


@compiled
def test_the_stuck_kernel_is_its_python():
    rng = np.random.default_rng(11)
    n = len(CHANNELS)
    values = rng.normal(size=(400, n)) * rng.choice([0.0, 0.001, 1.0], size=(400, n))  # held, dithered, live
    values[:, 8] = np.where(np.arange(400) % 97 < 60, 10.0, 0.5)  # BodyVx: moving, then not
    values[rng.random((400, n)) < 0.02] = np.nan
    fresh = rng.random((400, n)) < 0.8
    valid = rng.random((400, n)) < 0.97

    def make():
        st = dict(
            lo=np.full(n, np.nan),
            hi=np.full(n, np.nan),
            start=np.zeros(n, np.int64),
            moved=np.zeros(n, bool),
            en=np.zeros(n, bool),
            latched=np.zeros(n, bool),
            res=np.zeros(n, np.int8),
            stuck=np.zeros(n, bool),
            still=np.zeros(n, bool),
        )
        watched = np.ones(n, bool)
        watched[16:] = False
        band = np.full(n, 0.0015)

        def args(k, state=False):
            keys = ("lo", "hi", "start", "moved", "en", "latched", "res", "stuck", "still")
            if state:
                return [st[x] for x in keys]
            return (values[k], fresh[k], valid[k], watched, band, 8, 2.0, k, 90, 6, *[st[x] for x in keys])

        return args

    for got, ref in _both(_stuck_step, make, 400):
        assert got == ref


@compiled
def test_the_bias_kernel_is_its_python():
    rng = np.random.default_rng(12)
    r = rng.normal(size=(600, 7)) * np.r_[[0.01] * 4, [200.0] * 3] + np.r_[[0.0] * 4, [150.0, 0.0, -80.0]]
    ok = rng.random((600, 7)) < 0.95
    thr = np.r_[[0.008] * 4, [100.0] * 3]

    def make():
        st = [np.zeros(7), np.zeros(7), np.zeros(7, np.int64)] + [np.zeros(7, bool) for _ in range(4)]

        def args(k, state=False):
            return st if state else (r[k], ok[k], 0.01, 300, 6, thr, *st)

        return args

    for got, ref in _both(_bias_step, make, 600):
        assert got == ref


@compiled
def test_the_bias_fit_kernel_is_its_python():
    rng = np.random.default_rng(13)
    for k in range(500):
        delta = rng.normal(size=4) * 200.0
        dm = OFFSET_DIRECTIONS @ (delta * (rng.random(4) < 0.3)) + rng.normal(size=3) * rng.choice([1.0, 60.0])
        if k % 50 == 0:
            dm[k % 3] = np.nan
        small = rng.random(7) < 0.8
        outs = []
        for fn in (_bias_fit, _bias_fit.py_func):
            conv, res = np.zeros(4, bool), np.zeros(4, np.int8)
            fn(dm, delta, OFFSET_DIRECTIONS, 100.0, small, conv, res)
            outs.append((conv.tobytes(), res.tobytes()))
        assert outs[0] == outs[1]


def test_without_the_compiler_the_ecu_sends_the_golden_frames():
    code = (
        "import sys; sys.path.insert(0, 'tools'); import golden; from ecu_fdi.core import jit; "
        "print(jit.BACKEND); "
        "ref = (golden.GOLDEN / 'ecu_fault.log').read_text(encoding='ascii'); "
        "got = golden.ecu_log(golden.INPUTS / 'bs2.log.gz'); "
        "print(golden.first_difference(ref, got))"
    )
    env = {**os.environ, "ECU_FDI_NO_JIT": "1"}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, check=True)
    backend, diff = out.stdout.strip().splitlines()
    assert backend.startswith("python (ECU_FDI_NO_JIT")
    assert diff == "None"


def _drive(seed: int, ticks: int):
    """Seeded inputs of a moving car for the generator: values near a drive's, with stale
    samples, invalid channels and NaNs now and then (so channels go down and restart)."""
    rng = np.random.default_rng(seed)
    n = len(CHANNELS)
    base = np.r_[[3500.0] * 4, [0.0] * 4, 10.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, [20.0] * 4]
    scale = np.r_[[300.0] * 4, [0.2] * 4, 0.1, 0.1, 0.05, 0.05, 0.05, 0.02, 0.01, 0.01, [5.0] * 4]
    values = base + scale * rng.normal(size=(ticks, n))
    fresh = rng.random((ticks, n)) < 0.9
    valid = np.ones((ticks, n), dtype=bool)
    valid[ticks // 2 : ticks // 2 + 20, 9] = False  # BodyVy lost for 0.1 s: the damper channels restart
    valid[ticks // 3, 2] = False  # a corner's force for one tick
    values[(2 * ticks) // 3, 5] = np.nan  # a wheel speed that is not a number
    return values, fresh, valid


@compiled
@pytest.mark.parametrize("calibration", ["default", "nonlinear"])
def test_the_generator_kernel_is_its_python(calibration):
    from ecu_fdi.core.calibration import load_calibration
    from ecu_fdi.core.residuals import ResidualGenerator, _generator_tick

    cal = load_calibration(None if calibration == "default" else ROOT / "ecu_fdi/core/calibrations/nonlinear.toml")
    a, b = ResidualGenerator(cal), ResidualGenerator(cal)
    assert (a._shape is not None) == (calibration == "nonlinear")
    values, fresh, valid = _drive(21, 900)
    usable_seen = 0
    for k in range(len(values)):
        sa = a.step(values[k], fresh[k], valid[k])
        _generator_tick.py_func(values[k], fresh[k], valid[k], *b._kargs)
        # every output and every state array the same bytes (a NaN or a signed zero counts)
        assert [x.tobytes() for x in a._kargs] == [x.tobytes() for x in b._kargs], f"tick {k}"
        usable_seen += int(sa.usable.all())
    assert 200 < usable_seen < 900 - 3 * 20  # the residuals became usable, and were lost at each dropout


@compiled
def test_the_body_test_kernels_are_their_python_and_numpy():
    from ecu_fdi.core.body_test import _covariance_fold, _inverse3, _reduction, _whitened_sums

    rng = np.random.default_rng(22)
    for k in range(200):
        # a PSD normal matrix, full rank or not (a rival whose regressors are zero, or collinear)
        X = rng.normal(size=(40, 4))
        if k % 3 == 1:
            X[:, 2] = 0.0
        if k % 3 == 2:
            X[:, 3] = 2.0 * X[:, 1]
        A, b = X.T @ X, X.T @ rng.normal(size=40)
        cols = np.array([0, 1, 2, 3], dtype=np.intp)
        got = _reduction(A, b, cols, 4)
        assert got == _reduction.py_func(A, b, cols, 4)
        ref = float(b @ np.linalg.lstsq(A, b, rcond=None)[0])
        assert got == pytest.approx(ref, rel=1e-9)
    for _ in range(50):
        c = np.cov(rng.normal(size=(3, 30)))
        W, W2 = np.zeros((3, 3)), np.zeros((3, 3))
        _inverse3(c, W)
        _inverse3.py_func(c, W2)
        assert W.tobytes() == W2.tobytes()
        np.testing.assert_allclose(W, np.linalg.inv(c + 1e-12 * np.trace(c) * np.eye(3)), rtol=1e-9)
        Xb, rr, Wc = rng.normal(size=(10, 3, 14)), rng.normal(size=(10, 3)), W
        dA, db, dA2, db2 = np.zeros((14, 14)), np.zeros(14), np.zeros((14, 14)), np.zeros(14)
        _whitened_sums(Wc, Xb, rr, dA, db)
        _whitened_sums.py_func(Wc, Xb, rr, dA2, db2)
        assert dA.tobytes() == dA2.tobytes() and db.tobytes() == db2.tobytes()
        XW = np.matmul(Wc, Xb)
        np.testing.assert_allclose(dA, np.einsum("tki,tkj->ij", Xb, XW), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(db, np.einsum("tki,tk->i", XW, rr), rtol=1e-9, atol=1e-9)
        quiet = rng.random(10) < 0.7
        for n0, cov_n in ((0, 1000), (995, 1000)):  # the expanding mean, then the exponential one
            cov = np.eye(3) * 2.0
            m = _covariance_fold(rr, quiet, cov, n0, cov_n)
            q = rr[quiet]
            assert m == len(q)
            if n0 + m <= cov_n:
                ref = (np.eye(3) * 2.0 * n0 + q.T @ q) / (n0 + m)
            else:
                a = 1.0 - 1.0 / cov_n
                ref = a**m * np.eye(3) * 2.0 + (q.T * (a ** np.arange(m - 1, -1, -1) / cov_n)) @ q
            np.testing.assert_allclose(cov, ref, rtol=1e-12)


_NO_LATE_COMPILE = """
import gzip, json, sys
from pathlib import Path
from ecu_fdi.contract.logio import parse_candump_line
from ecu_fdi.core import body_test, residuals, sensor_monitor, sequential
from ecu_fdi.core.calibration import load_calibration
from ecu_fdi.core.ecu import Ecu
from ecu_fdi.shell.replay import replay

root = Path(sys.argv[1])
kernels = {f"{m.__name__}.{n}": getattr(m, n) for m in (residuals, body_test, sequential, sensor_monitor)
           for n in dir(m) if hasattr(getattr(m, n), "signatures")}
ecu = Ecu(load_calibration(root / "ecu_fdi/core/calibrations/nonlinear.toml"))
built = {k: len(v.signatures) for k, v in kernels.items()}
with gzip.open(root / "tests/golden/inputs/bs2.log.gz", "rt", encoding="ascii") as fh:
    res = replay([parse_candump_line(line) for line in fh if line.strip()], ecu)
print(json.dumps({"ticks": res.ticks, "built": built, "after": {k: len(v.signatures) for k, v in kernels.items()}}))
"""


@compiled
def test_no_kernel_compiles_after_the_ecu_is_built():
    """Every kernel is compiled (or loaded) for the types the ECU passes while it is built: a
    replay adds no signature, so a live ECU never compiles at a tick (seconds; far more in an
    emulator). In a fresh process (the dispatchers are per process), on the golden
    damper-fault input with the nonlinear calibration (the damper-shape bank)."""
    import json

    out = subprocess.run(
        [sys.executable, "-c", _NO_LATE_COMPILE, str(ROOT)], cwd=ROOT, capture_output=True, text=True, check=True
    )
    got = json.loads(out.stdout)
    assert got["ticks"] > 1000
    assert got["built"]["ecu_fdi.core.residuals._generator_tick"] == 1
    assert got["built"]["ecu_fdi.core.sensor_monitor._bias_step"] == 3  # r and usable read-only or not
    assert got["after"] == got["built"]
