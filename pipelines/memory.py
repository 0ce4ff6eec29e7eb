"""How the ETL process holds memory: its stages allocate and free numpy temporaries of tens to hundreds of MB.

Two defaults make such temporaries expensive on virtual machines, where every page fault is a trip to the
hypervisor (measured with ``bench/etl_vs_copy.py`` on the 2-core development VM):

- numpy asks for transparent huge pages on every array of 4 MB or more (``madvise``); each first touch of a
  2 MB huge page then costs far more than the 512 small pages it replaces. The maneuver labels of 9.7 M rows
  took 6.3 s with it and 0.9 s without.
- glibc serves every block over its mmap threshold (at most 32 MB) with a fresh mapping and returns it to the
  kernel on free, so the next temporary of that size is faulted in again, page by page.

Peak RSS stays what it was; the heap just does not shrink until the process exits.
"""

from __future__ import annotations

import ctypes
import ctypes.util

import numpy as np

HUGEPAGE_SWITCH = "_set_madvise_hugepage"
"""numpy's switch of its huge-page advice (numpy._core.multiarray, numpy >= 2). It is private, and numpy is not
pinned below 3: where it is gone, the advice stays on (slower stages on some VMs, same results) and the glibc
tuning still applies. ``NUMPY_MADVISE_HUGEPAGE=0``, read when numpy is imported, is the public way to turn the
advice off for a whole process (tests/reliability/test_memory.py checks the switch exists in the locked numpy)."""

M_TRIM_THRESHOLD = -1  # <malloc.h>: free memory at the heap top kept up to this many bytes
M_MMAP_MAX = -4  # <malloc.h>: blocks that may be served by mmap at once; 0 = none, all from the heap


def tune_process_memory() -> None:
    """Turns off numpy's huge-page advice (where this numpy has the switch, :data:`HUGEPAGE_SWITCH`) and makes
    glibc's malloc keep freed blocks for reuse (a no-op under another C library)."""
    switch = getattr(getattr(getattr(np, "_core", None), "multiarray", None), HUGEPAGE_SWITCH, None)
    if callable(switch):
        switch(False)
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt(M_MMAP_MAX, 0)
    mallopt(M_TRIM_THRESHOLD, 2**31 - 1)
