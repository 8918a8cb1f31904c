"""How long trials are cut into chunks, so that their temporaries stay small.

Numpy computations over a whole long trial allocate temporaries of hundreds of MB, and each one
is fresh memory from the system: on the project's machine the system time of providing it
exceeded the computation's own user time (``bench/scaling.py``). A computation that is
independent per frame (or per segment) therefore runs on chunks of about ``CHUNK_BYTES`` of
temporaries, which the allocator then reuses. Chunking never changes which values are computed.
"""

from __future__ import annotations

CHUNK_BYTES = 8 << 20  # temporaries per chunk, bytes


def chunk_length(per_item_bytes: int, minimum: int = 1) -> int:
    """Items (frames or segments) per chunk when each takes ``per_item_bytes`` of temporaries:
    about ``CHUNK_BYTES`` a chunk, and at least ``minimum`` items."""
    return max(minimum, CHUNK_BYTES // max(per_item_bytes, 1))
