"""glibc allocator settings (``mallopt``) for the two kinds of process this project runs.

A training process reuses the same large activation buffers every step, so it keeps them in
the heap; a server receives large request messages now and then, so it maps them and gives
them back. Both are no-ops (False) off glibc.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

M_MMAP_THRESHOLD = -3  # glibc mallopt parameters
M_ARENA_MAX = -8


def mallopt(*settings: tuple[int, int]) -> bool:
    """Apply ``(parameter, value)`` pairs with glibc's ``mallopt``; True if all were taken."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return all([bool(libc.mallopt(param, value)) for param, value in settings])
    except (OSError, AttributeError):  # musl and others have no mallopt
        return False


def malloc_trim() -> bool:
    """Hand the heap's free pages back to the system (glibc's ``malloc_trim(0)``); True if
    any were. Free memory between live allocations stays resident otherwise: after a burst
    of hostile calls (threads' buffers, refused messages, grpc-core's per-call state) the
    heap holds holes that later calls of other sizes do not reuse. A no-op (False) off glibc."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(libc.malloc_trim(0))
    except (OSError, AttributeError):
        return False
