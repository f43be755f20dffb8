"""Every message from the bus is untrusted input. What a process loop uses to read it without ever raising:

- `Refusals`: counters of refused messages (malformed, oversize, not fitting, out of order) per key family of
  `common.protocol.keys` (worker, weights, latest_weights, rollouts, metrics; status messages count under
  metrics), with a log line at most every `period` seconds; `metrics()` gives them as `refused_<family>` for
  the role's Metrics.
- `finite` / `number`: a finite float from a decoded value / map entry, or a default (a peer may put a string where a number belongs).

Size caps per message type are part of decoding (`common.protocol.MAX_BYTES`, checked before any unpacking).
"""

from __future__ import annotations

import math
import sys
import time

class Refusals:
    """Counts refused messages per key family; logs the first and then at most one line per `period` s."""

    def __init__(self, who: str, period: float = 10.0, out=None):
        self.who, self.period, self.out = who, period, out
        self.counts: dict[str, int] = {}
        self._last_log = -math.inf

    def add(self, family: str, why: object) -> None:
        self.counts[family] = self.counts.get(family, 0) + 1
        now = time.monotonic()
        if now - self._last_log >= self.period:
            self._last_log = now
            print(f"[{self.who}] refused a {family} message ({self.total} refused so far: {self.counts}): "
                  f"{str(why)[:300]}", file=self.out or sys.stderr, flush=True)

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def metrics(self) -> dict[str, int]:
        return {f"refused_{k}": v for k, v in self.counts.items()}


def finite(v: object, default: float = 0.0) -> float:
    """`v` as a finite float; `default` when it is not a number (bool included) or not finite."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return default
    v = float(v)
    return v if math.isfinite(v) else default


def number(values: dict, key: str, default: float = 0.0) -> float:
    """values[key] as a finite float; `default` when it is missing, not a number or not finite."""
    return finite(values.get(key, default), default) if isinstance(values, dict) else default
