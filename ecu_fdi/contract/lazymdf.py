"""python-can's MF4 support, loaded when an MF4 file is first opened rather than at ``import can``.

python-can imports ``can.io.mf4`` with the rest of ``can.io``, and that module imports
asammdf (with pandas and sympy behind it) whenever asammdf is installed (the ``mdf``
extra), whether a program ever touches an MF4 file or not (python-can issue #935). That is
about 0.9 s of every start-up of our commands on the host, and 14-24 s in the emulated
kernel of ``tools/vcan_vm.py``, where every file opened over 9p costs milliseconds; none of
our commands needs it unless it reads or writes an ``.mf4`` trace.

:func:`defer` (called by ``ecu_fdi.contract`` when it is imported, before anything of ours
imports python-can) puts a finder in front of ``sys.meta_path`` that sees only
``can.io.mf4``. While that module runs for the first time, ``asammdf`` is hidden
(``sys.modules["asammdf"] = None``, so its ``import asammdf`` fails as it would where
asammdf is not installed, which python-can handles), and its ``MF4Reader`` and
``MF4Writer`` get an ``__init__`` that first calls :func:`load`. :func:`load` imports
asammdf and re-runs ``can.io.mf4`` in the same module object (``importlib.reload``), so
that the module's globals, which those classes' methods read, are the ones asammdf
provides. The first MF4 file opened, by our code or by any other user of python-can in
the process, therefore behaves as if asammdf had been imported at the start; a missing or
broken asammdf still gives python-can's own error. The finder removes itself at its first
use, and does nothing if python-can's MF4 module or asammdf was imported before.
``tests/test_trace_formats.py`` checks an MF4 trace through a fresh process.
"""

from __future__ import annotations

import functools
import importlib
import importlib.abc
import importlib.machinery
import sys
from types import ModuleType

_MODULE = "can.io.mf4"


class _DeferringLoader(importlib.abc.Loader):
    """Runs ``can.io.mf4`` with asammdf hidden, then arms its classes (see the module doc)."""

    def __init__(self, real: importlib.abc.Loader) -> None:
        self.real = real

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType | None:
        return self.real.create_module(spec)

    def exec_module(self, module: ModuleType) -> None:
        sys.modules["asammdf"] = None  # type: ignore[assignment]  # `import asammdf` raises ImportError
        try:
            self.real.exec_module(module)
        finally:
            if "asammdf" in sys.modules and sys.modules["asammdf"] is None:
                del sys.modules["asammdf"]
        for name in ("MF4Reader", "MF4Writer"):
            cls = getattr(module, name, None)
            if isinstance(cls, type):
                cls.__init__ = _loading_first(cls.__init__)  # type: ignore[method-assign]


class _DeferringFinder(importlib.abc.MetaPathFinder):
    """Finds ``can.io.mf4`` once, as the path finder would, with :class:`_DeferringLoader`."""

    def find_spec(self, fullname, path, target=None):  # noqa: ANN001, ANN201 (importlib's protocol)
        if fullname != _MODULE:
            return None
        with_asammdf_already = "asammdf" in sys.modules
        _remove_finder()
        spec = importlib.machinery.PathFinder.find_spec(fullname, path, target)
        if spec is None or spec.loader is None or with_asammdf_already:
            return spec
        spec.loader = _DeferringLoader(spec.loader)
        return spec


def _loading_first(init):  # noqa: ANN001, ANN202
    @functools.wraps(init)
    def __init__(self, *args, **kwargs) -> None:  # noqa: ANN001, ANN002, ANN003
        load()
        init(self, *args, **kwargs)

    return __init__


def _remove_finder() -> None:
    sys.meta_path[:] = [f for f in sys.meta_path if not isinstance(f, _DeferringFinder)]


def defer() -> None:
    """Load python-can's MF4 support (and asammdf) at the first MF4 file, not at ``import can``."""
    if _MODULE in sys.modules or "asammdf" in sys.modules:
        return
    if not any(isinstance(f, _DeferringFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, _DeferringFinder())


def deferred() -> bool:
    """True while python-can's MF4 module runs without asammdf because of :func:`defer`."""
    module = sys.modules.get(_MODULE)
    return module is not None and isinstance(module.__spec__.loader, _DeferringLoader) and module.asammdf is None


def load() -> None:
    """Give python-can's MF4 module its asammdf now, if :func:`defer` held it back (idempotent)."""
    if not deferred():
        return
    try:
        importlib.import_module("asammdf")
    except ImportError:
        return  # python-can's MF4 classes then raise their own "asammdf is not available"
    importlib.reload(sys.modules[_MODULE])
