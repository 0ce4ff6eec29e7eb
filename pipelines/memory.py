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

from numpy._core.multiarray import _set_madvise_hugepage  # numpy >= 2 (uv.lock pins it)

M_TRIM_THRESHOLD = -1  # <malloc.h>: free memory at the heap top kept up to this many bytes
M_MMAP_MAX = -4  # <malloc.h>: blocks that may be served by mmap at once; 0 = none, all from the heap


def tune_process_memory() -> None:
    """Turns off numpy's huge-page advice and makes glibc's malloc keep freed blocks for reuse (the latter a
    no-op under another C library)."""
    _set_madvise_hugepage(False)
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt(M_MMAP_MAX, 0)
    mallopt(M_TRIM_THRESHOLD, 2**31 - 1)
