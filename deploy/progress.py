"""Progress-line helpers shared by the deploy entry points."""

from __future__ import annotations

import math


def fmt_eta(seconds: float) -> str:
    """H:MM:SS, or "?" when the rate is not known yet (infinite, NaN or negative)."""
    if not math.isfinite(seconds) or seconds < 0:
        return "?"
    s = int(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"
