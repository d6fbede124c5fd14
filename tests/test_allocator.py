"""The control processes' allocator setting (teleop.transport.timing.steady_allocator): large blocks freed go back.

The pattern is the one that made the slave grow in long sessions: a large
block freed once (glibc then raises its mmap threshold to that size), then
blocks of a palpation record's size allocated with small long-lived ones
between them, and freed.  Each case runs in a fresh interpreter, so the
allocator starts from its defaults; the case without the setting shows
that the check can fail.
"""

from __future__ import annotations

import json
import platform
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(not (sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"),
                                reason="mallopt thresholds are glibc's (Linux)")

PATTERN = r"""
import ctypes, json, sys
from teleop.transport.timing import steady_allocator

def rss_kb():
    with open("/proc/self/status") as fh:
        return next(int(line.split()[1]) for line in fh if line.startswith("VmRSS:"))

set_ok = steady_allocator() if sys.argv[1] == "steady" else None
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
big = libc.malloc(4 << 20)            # a large block, mapped ...
ctypes.memset(big, 1, 4 << 20)
libc.free(big)                        # ... and freed: glibc's default raises its mmap threshold to 4 MB
before = rss_kb()
blocks, smalls = [], []
for _ in range(200):                  # 200 blocks of 300 kB (a pickled palpation record), small ones between
    b = libc.malloc(300_000)
    ctypes.memset(b, 1, 300_000)
    blocks.append(b)
    smalls.append(libc.malloc(20_000))   # from the heap top, right after the block
for b in blocks:
    libc.free(b)
after = rss_kb()
print(json.dumps({"set": set_ok, "kept_MB": (after - before) / 1024}))
"""


def kept_after_free(mode: str) -> dict:
    out = subprocess.run([sys.executable, "-c", PATTERN, mode], capture_output=True, text=True, timeout=60, check=True)
    return json.loads(out.stdout)


def test_large_blocks_freed_return_to_the_system_with_the_steady_allocator():
    steady = kept_after_free("steady")
    assert steady["set"] is True
    # 60 MB allocated and freed: at most 5 MB stays resident
    assert steady["kept_MB"] < 5.0, steady


def test_without_it_the_same_pattern_keeps_the_memory():
    # the control case: glibc's default keeps most of the 60 MB (so the test above can fail)
    default = kept_after_free("default")
    assert default["kept_MB"] > 30.0, default
