"""Helpers shared by the benchmark scripts: machine description and percentiles."""

from __future__ import annotations

import os
import platform
import sys

import numpy as np


def machine() -> str:
    cpu = "unknown CPU"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, Python {sys.version.split()[0]}"


def percentiles(samples_s, ps=(50, 90, 99)) -> dict[str, float]:
    """Percentiles of a list of durations in seconds, returned in microseconds."""
    arr = np.asarray(samples_s, dtype=float) * 1e6
    return {f"p{p}": float(np.percentile(arr, p)) for p in ps} | {"mean": float(arr.mean()), "n": int(arr.size)}
