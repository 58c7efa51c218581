"""Progress that every run shows: a tqdm bar on a terminal, a log line at a fixed interval elsewhere.

Background runs (``nohup``, CI, a scheduler) write stderr to a file, where tqdm's carriage-return
bar is either hidden (``disable=None``) or a wall of partial lines. :func:`progress` gives the bar
when stderr is a terminal and otherwise logs ``desc: done / total (pct), rate, elapsed, ETA``
every ``interval`` seconds (``SGFORMER_PROGRESS_INTERVAL``, default 30) and once at the end::

    for pair in progress(pairs, desc="dense matching", unit="pair"):
        ...
    bar = progress(total=steps, initial=step, desc="training", unit="step")
    bar.update(1); bar.set_postfix(loss="0.42"); bar.close()
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Iterable, Iterator
from typing import Any

from tqdm import tqdm

logger = logging.getLogger("sgformer_hloc.progress")

ENV_INTERVAL = "SGFORMER_PROGRESS_INTERVAL"


def _fmt_time(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class LogProgress:
    """tqdm's counting interface (iteration, ``update``, ``set_postfix``, ``close``, context
    manager) that reports through :mod:`logging` every ``interval`` seconds."""

    def __init__(self, iterable: Iterable | None = None, total: int | None = None, desc: str = "",
                 unit: str = "it", initial: int = 0, interval: float = 30.0, disable: bool = False,
                 log: logging.Logger | None = None, **_: Any):
        self.iterable = iterable
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)  # type: ignore[arg-type]
        self.total, self.desc, self.unit = total, desc, unit
        self.n = self.start_n = initial
        self.interval, self.disable = interval, disable
        self.log = log or logger
        self.postfix = ""
        self.t0 = self.last = time.monotonic()
        self.closed = False

    def __iter__(self) -> Iterator:
        for item in self.iterable:  # type: ignore[union-attr]
            yield item
            self.update(1)
        self.close()

    def __len__(self) -> int:
        return self.total or 0

    def __enter__(self) -> LogProgress:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def set_postfix(self, ordered_dict: dict | None = None, refresh: bool = True, **kwargs: Any) -> None:
        items = {**(ordered_dict or {}), **kwargs}
        self.postfix = ", ".join(f"{k}={v}" for k, v in items.items())

    def set_description(self, desc: str | None = None, refresh: bool = True) -> None:
        self.desc = desc or ""

    def refresh(self) -> None:
        pass

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        if not self.disable and now - self.last >= self.interval:
            self.last = now
            self._report(now)

    def line(self, now: float | None = None) -> str:
        now = time.monotonic() if now is None else now
        elapsed = now - self.t0
        done = self.n - self.start_n
        rate = done / elapsed if elapsed > 0 else 0.0
        parts = [f"{self.n}/{self.total} {self.unit}" if self.total else f"{self.n} {self.unit}"]
        if self.total:
            parts[0] += f" ({100 * self.n / self.total:.0f}%)"
        parts.append(f"{rate:.3g} {self.unit}/s" if rate >= 1 or rate == 0 else f"{1 / rate:.3g} s/{self.unit}")
        parts.append(f"elapsed {_fmt_time(elapsed)}")
        if self.total and rate > 0 and self.n < self.total:
            parts.append(f"ETA {_fmt_time((self.total - self.n) / rate)}")
        if self.postfix:
            parts.append(self.postfix)
        return f"{self.desc}: " + ", ".join(parts) if self.desc else ", ".join(parts)

    def _report(self, now: float) -> None:
        self.log.info("%s", self.line(now))

    def close(self) -> None:
        if not self.closed and not self.disable and self.n > self.start_n:
            self._report(time.monotonic())
        self.closed = True


def progress(iterable: Iterable | None = None, *, interactive: bool | None = None, **kwargs: Any) -> Any:
    """A tqdm bar when stderr is a terminal (``interactive`` overrides), else a :class:`LogProgress`.

    ``kwargs`` are tqdm's (``total``, ``desc``, ``unit``, ``initial``, ``disable``, ``leave``, ...);
    ``disable=None`` (tqdm's "hide when not a terminal") means enabled here, since the log line is
    what a non-terminal run shows.
    """
    if interactive is None:
        interactive = bool(getattr(sys.stderr, "isatty", lambda: False)())
    if kwargs.get("disable") is None:
        kwargs["disable"] = False
    if interactive:
        return tqdm(iterable, **kwargs)
    interval = float(os.environ.get(ENV_INTERVAL, "30"))
    return LogProgress(iterable, interval=interval, **kwargs)


__all__ = ["progress", "LogProgress", "ENV_INTERVAL"]
