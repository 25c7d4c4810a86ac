"""Progress on stderr for long replays: tqdm's bar where it is installed, a plain line otherwise.

The ECU for a car depends on neither (``pip install suspension-fdi``); the bench extras
bring tqdm. Without it, a count of the frames read is printed every few seconds.
"""

from __future__ import annotations

import sys
import time


class _Lines:
    """``N frames read`` every ``every_s`` seconds, then the total."""

    def __init__(self, desc: str, every_s: float = 2.0) -> None:
        self.desc, self.every_s = desc, every_s
        self.n = 0
        self._next = time.monotonic() + every_s

    def update(self, n: int) -> None:
        self.n += n
        if time.monotonic() >= self._next:
            print(f"{self.desc}: {self.n:,} frames read", file=sys.stderr, flush=True)
            self._next = time.monotonic() + self.every_s

    def close(self) -> None:
        pass


def frame_progress(desc: str):
    """An object with ``update(n_frames)`` and ``close()``."""
    try:
        from tqdm import tqdm
    except ImportError:
        return _Lines(desc)
    return tqdm(unit=" frames", unit_scale=True, file=sys.stderr, desc=desc, leave=False)
