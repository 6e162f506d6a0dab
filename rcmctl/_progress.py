"""Progress of long work on stderr: a tqdm bar on a terminal, plain lines otherwise.

A log file or CI gets one line per unit (a scenario x method in compare, a block of frames
in perceive) instead of a bar's carriage returns. Nothing is printed to stdout, so a
command's results stay machine-readable.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    """`update(n)` after each unit of work; `close()` at the end (or use as a context).

    Args:
        total: units expected (None if unknown).
        desc: what is being done, e.g. "perceive frames".
        every: on a non-terminal, print a line every `every` units (and at the last one).
    """

    def __init__(self, total: int | None, desc: str, every: int = 1, stream: TextIO | None = None):
        self.total = total
        self.desc = desc
        self.every = max(1, int(every))
        self.stream = stream if stream is not None else sys.stderr
        self.done = 0
        self._t0 = time.perf_counter()
        self._bar = None
        if self.stream.isatty():
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=desc, file=self.stream, leave=False)

    def update(self, n: int = 1, note: str = "") -> None:
        self.done += n
        if self._bar is not None:
            self._bar.update(n)
            if note:
                self._bar.set_postfix_str(note)
            return
        if self.done % self.every == 0 or (self.total is not None and self.done >= self.total):
            of = f"/{self.total}" if self.total is not None else ""
            elapsed = time.perf_counter() - self._t0
            tail = f": {note}" if note else ""
            print(f"{self.desc} {self.done}{of} ({elapsed:.1f} s){tail}", file=self.stream)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
