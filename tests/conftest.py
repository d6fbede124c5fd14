"""Shared fixtures.  Every test seeds its own numpy.random.default_rng."""

from __future__ import annotations

import numpy as np
import pytest

from device.models.kinematics import OmniKinematics


@pytest.fixture(scope="session", autouse=True)
def compiled_core():
    """Compile (or load) the numba kernels once, before any test starts a control process: the processes a
    test starts then load the cache instead of compiling side by side inside the test's time limits."""
    from teleop.nodes.process import warm_up_compiled_core

    return warm_up_compiled_core()


@pytest.fixture
def kin() -> OmniKinematics:
    return OmniKinematics()


def random_states(rng: np.random.Generator, kin: OmniKinematics, n: int):
    """n random (q, q̇, q̈) inside the joint limits (0.1 rad margin)."""
    lo = np.asarray(kin.limits.lower) + 0.1
    hi = np.asarray(kin.limits.upper) - 0.1
    for _ in range(n):
        yield rng.uniform(lo, hi), rng.normal(0.0, 2.0, 3), rng.normal(0.0, 20.0, 3)


def rel_error(got, want, floor: float = 1e-300) -> float:
    """max |got − want| / max(max |want|, floor): the relative error the compiled paths' bounds are stated in."""
    got, want = np.asarray(got, float), np.asarray(want, float)
    return float(np.max(np.abs(got - want)) / max(float(np.max(np.abs(want))), floor))
