"""Progress on a terminal: one line, rewritten in place (tqdm), for runs that take a while.

Shown on stderr only when it is a terminal and not ``quiet``: in a log file, a pipe or CI nothing
is written, so the output stays what it was. ``RunProgress`` is a multi-process run (simulated time
of the duration, real-time factor, V2X beacons lost so far); ``StepsProgress`` a list of jobs
(``testbed paper``'s runs).
"""

from __future__ import annotations

import sys
import time


def _bar(total: float, *, desc: str, unit: str, quiet: bool, bar_format: str | None = None):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, disable=True if quiet else None,
                mininterval=0.25, dynamic_ncols=True, leave=False, bar_format=bar_format)


class RunProgress:
    """``desc: 12.3/200.0 s |####    | 00:03, 22.4x real time, V2X lost 12 of 480``; the real-time
    factor counts from the first step seen (start-up is in the elapsed time, not in the factor)."""

    def __init__(self, desc: str, duration_s: float, *, quiet: bool = False) -> None:
        self._bar = _bar(duration_s, desc=desc, unit="s", quiet=quiet,
                         bar_format="{desc}: {n:.1f}/{total:.1f} s |{bar}| {elapsed}{postfix}")
        self._first: tuple[float, float] | None = None  # (wall, sim) of the first step seen
        self._sim_s = 0.0

    @property
    def enabled(self) -> bool:
        return not self._bar.disable

    def update(self, sim_s: float, *, sent: int | None = None, delivered: int | None = None) -> None:
        if not self.enabled or sim_s < self._sim_s:
            return
        now = time.monotonic()
        if self._first is None and sim_s > 0:
            self._first = (now, sim_s)
        parts = []
        if self._first is not None and now > self._first[0]:
            parts.append(f"{(sim_s - self._first[1]) / (now - self._first[0]):.1f}x real time")
        if sent:
            parts.append(f"V2X lost {sent - (delivered or 0)} of {sent}")
        self._bar.set_postfix_str(", ".join(parts), refresh=False)
        self._bar.update(sim_s - self._sim_s)
        self._sim_s = sim_s

    def close(self) -> None:
        self._bar.close()


class StepsProgress:
    """``desc: 3/14 |###     | idm``: one step per job, the current job's name after the bar."""

    def __init__(self, desc: str, total: int, *, quiet: bool = False) -> None:
        self._bar = _bar(total, desc=desc, unit="run", quiet=quiet,
                         bar_format="{desc}: {n}/{total} |{bar}| {elapsed}{postfix}")

    def start(self, name: str) -> None:
        self._bar.set_postfix_str(name)

    def done(self) -> None:
        self._bar.update(1)

    def close(self) -> None:
        self._bar.close()
