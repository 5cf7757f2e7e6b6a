"""Process-level runtime settings for the simulation workers (the memory allocator).

glibc's ``malloc`` serves every request above its mmap threshold (128 KiB at start, raised
dynamically only as far as the last freed mapping) with a fresh ``mmap`` and returns it to the
kernel on ``free``. The diffusion sampler allocates buffers of 2-4 MB per layer and step (the FFN's
hidden block, the attention weights of 256 samples); each fresh mapping is paid again in page
faults on first touch (``bench.sah_bench`` counts them and times both settings: N = 256 sampling
ran 1.07-1.44x faster with one thread and 1.26-1.33x with two in the runs of 2026-12-17).
:func:`tune_allocator` raises the mmap threshold to 32 MiB and the trim threshold to 128 MiB, so
those buffers are reused from the heap. The numbers computed are unchanged (only where memory
comes from); the cost is that up to 128 MiB of freed heap stays with the process.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os
import sys

#: mallopt parameter numbers (glibc ``malloc.h``).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 32 * 1024 * 1024
TRIM_THRESHOLD_BYTES = 128 * 1024 * 1024


@functools.cache
def tune_allocator() -> bool:
    """Raise glibc's mmap and trim thresholds once per process (module docstring).

    Returns:
        True when the thresholds are set (now or earlier); False off glibc, or when the
        environment variable ``SAH_MALLOC_TUNING`` is ``0`` (then nothing is changed).
    """
    if os.environ.get("SAH_MALLOC_TUNING", "1") != "0" and sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            mallopt = libc.mallopt
        except (OSError, AttributeError):  # not glibc (musl has no mallopt)
            return False
        mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
        return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(
            mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))
    return False
