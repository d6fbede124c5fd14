"""Desired-force profiles that excite tissue identification."""

from __future__ import annotations

import math


def paper_profile(t: float) -> float:
    """Eq 22 (docs/method.md, eq 22), N: F_d(t) = 0.9 − 0.3 cos(π t) + 0.2 sin(0.3 π t).

    Two frequencies (0.5 Hz and 0.15 Hz) excite both parameters of each
    model; the force stays within 0.60–1.36 N (0.79–1.36 N after the first second).
    """
    return 0.9 - 0.3 * math.cos(math.pi * t) + 0.2 * math.sin(0.3 * math.pi * t)
