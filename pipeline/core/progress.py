"""Progress of long loops: a bar on a terminal (or in Jupyter), periodic INFO log lines elsewhere
(logs, nohup), so a run is never silent for minutes."""

from __future__ import annotations

import logging
import sys
import time
from typing import Optional

log = logging.getLogger("cmgpipe.progress")


def interactive() -> bool:
    """True on a terminal or in a Jupyter kernel (where a bar renders)."""
    return sys.stderr.isatty() or "ipykernel" in sys.modules


class Meter:
    """Counts ``unit`` items of a fixed ``total``: a tqdm bar when ``bar`` is true, else a log line every
    ``interval`` seconds (rate and ETA) and one at the end. ``update(n)`` after the items are done."""

    def __init__(
        self, total: int, desc: str, unit: str, bar: bool = False, interval: float = 30.0, done: int = 0
    ):
        self.total, self.desc, self.unit, self.interval = int(total), desc, unit, interval
        self.done, self.t0 = int(done), time.perf_counter()  # ``done``: finished before (a resumed run)
        self._first, self._last = self.done, self.t0
        self._bar = None
        if bar:
            from tqdm.auto import tqdm

            self._bar = tqdm(
                total=self.total, initial=self.done, desc=desc, unit=unit, leave=False, mininterval=0.5
            )

    def update(self, n: int) -> None:
        self.done += int(n)
        if self._bar is not None:
            self._bar.update(n)
            return
        now = time.perf_counter()
        if now - self._last >= self.interval:
            self._last = now
            log.info("%s: %s", self.desc, self.line(now))

    def line(self, now: Optional[float] = None) -> str:
        dt = (now or time.perf_counter()) - self.t0
        rate = (self.done - self._first) / dt if dt > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("inf")
        pct = 100.0 * self.done / self.total if self.total else 100.0
        left = f", {eta / 60:.1f} min left" if eta != float("inf") and self.done < self.total else ""
        units = self.unit + ("es" if self.unit.endswith(("ch", "sh", "s", "x")) else "s")
        return f"{self.done:,}/{self.total:,} {units} ({pct:.0f}%), {rate:,.1f} {units}/s{left}"

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        elif self.done > self._first and time.perf_counter() - self.t0 >= self.interval:
            log.info("%s: done, %s", self.desc, self.line())

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
