"""The C allocator set to keep the memory a job frees, for the next job to use again.

A job allocates the same large buffers over and over: decoded pictures (450 KB each at
640 px, some fifty kept a demo), float images of a frame (3.7 MB), tensors. glibc's
``malloc`` maps blocks that large afresh and unmaps them when freed, or trims them off
its heaps, and every page of a block mapped afresh costs a page fault when first written.
A dim demo decoded on two threads took 11 000 faults and 129 ms of CPU that way, against
2 faults and 94 ms with the thresholds below (the same pictures).

So blocks up to :data:`MMAP_THRESHOLD` come from the heaps, and freed memory is handed back
to the system only beyond :data:`TRIM_THRESHOLD` at a heap's top: the daemon's memory stays
near its largest job's, which the cell PC can spare. An operator's own ``MALLOC_*_``
environment variables (glibc's tunables) are left to rule.
"""

from __future__ import annotations

import ctypes
import os

#: blocks smaller than this come from the heaps (glibc's largest allowed on 64 bits)
MMAP_THRESHOLD = 32 << 20
#: free memory at a heap's top beyond this is handed back to the system
TRIM_THRESHOLD = 256 << 20
_M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
_M_MMAP_THRESHOLD = -3
_OPERATORS_OWN = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")


def keep_freed_memory() -> bool:
    """Set this process's allocator to keep freed memory (see the module docstring).
    Returns whether it was set: not where the C library has no ``mallopt`` (not glibc),
    nor where the environment sets the allocator already."""
    if any(name in os.environ for name in _OPERATORS_OWN) or "glibc.malloc." in os.environ.get(
        "GLIBC_TUNABLES", ""
    ):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (AttributeError, OSError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    mapped = mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)
    trimmed = mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)
    return bool(mapped and trimmed)
