"""What every command-line tool of the project shares: exit codes, errors, ``--version``.

Exit codes: 0 success, 1 a verdict that failed (``fdi-hil``), 2 bad input or environment
(``error: ...`` on stderr, no traceback unless ``--debug``), 130 interrupted. A closed
pipe (``ecu-fdi dtcs | head -1``) ends a tool quietly, like ``cat`` does.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
from collections.abc import Callable

from ecu_fdi.contract.errors import FdiError

EXIT_OK, EXIT_FAILED, EXIT_ERROR, EXIT_INTERRUPTED = 0, 1, 2, 130


def version() -> str:
    """The package version (``ecu_fdi.__version__``, which the wheel's metadata is built from)."""
    import ecu_fdi

    return ecu_fdi.__version__


def add_version(parser: argparse.ArgumentParser) -> None:
    """``--version``: the tool's name and the package version."""
    parser.add_argument("--version", action="version", version=f"{parser.prog} (suspension-fdi) {version()}")


def require_extra(prog: str, extra: str, *modules: str) -> None:
    """Raise FdiError ``PROG needs M: pip install 'suspension-fdi[EXTRA]'`` unless every module is installed."""
    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    if missing:
        raise FdiError(f"{prog} needs {', '.join(missing)}: pip install 'suspension-fdi[{extra}]'")


def guarded(run: Callable[[argparse.Namespace], int], args: argparse.Namespace, prog: str = "") -> int:
    """Run a command body: FdiError -> ``error: ...`` on stderr and exit 2 (the traceback
    only with ``--debug``), Ctrl-C -> exit 130, a closed stdout -> exit 0 quietly."""
    try:
        code = run(args)
        sys.stdout.flush()  # a closed pipe shows here, not at interpreter exit
        return code
    except FdiError as exc:
        if getattr(args, "debug", False):
            raise
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print(f"{prog + ': ' if prog else ''}interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # The reader went away (`| head`): what it wanted was written. Point stdout at
        # /dev/null so that the interpreter's final flush does not fail again.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_OK
