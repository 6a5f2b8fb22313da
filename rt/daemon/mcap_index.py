"""The MCAP writer's chunk index, packed: what a daemon that flushes a chunk every 0.5 s for hours keeps in memory.

The ``mcap`` package's ``Writer`` keeps one ``ChunkIndex`` object per chunk until ``finish`` writes them into the
file's summary. ``pack_chunk_indexes(writer)`` swaps that list for ``PackedChunkIndexes``, which keeps each index as
the bytes of its record instead: the same summary is written, the same readers read it
(``tests/test_daemon_telemetry.py`` bounds the memory per flush and reads the file back through mcap's indexed
reader). Where the writer does not have that list (another ``mcap`` version), nothing is changed.
"""
from __future__ import annotations


class PackedChunkIndexes:
    """Stands in for the mcap writer's list of ``ChunkIndex`` records, which it keeps until ``finish`` writes them
    into the summary: each is stored as its record bytes (~80 B in one bytearray) instead of as a Python object
    (~330 B in 9 small blocks). One chunk per 0.5 s flush made those objects grow the daemon's RSS by ~2 MB/h,
    and the small blocks kept pymalloc's pools resident between the short-lived ones (tracemalloc, a soak)."""

    def __init__(self) -> None:
        self._bytes = bytearray()
        self._n = 0

    def append(self, index) -> None:
        from mcap.data_stream import RecordBuilder

        rb = RecordBuilder()
        index.write(rb)
        self._bytes += rb.end()
        self._n += 1

    def __len__(self) -> int:
        return self._n

    def __iter__(self):  # finish(): ``for index in ...: index.write(summary_builder)``
        yield self

    def write(self, stream) -> None:
        stream.write(self._bytes)


def pack_chunk_indexes(writer) -> bool:
    """Install ``PackedChunkIndexes`` in an ``mcap.writer.Writer`` (before its first chunk); True when it did."""
    cur = getattr(writer, "_Writer__chunk_indices", None)
    if not isinstance(cur, list) or cur:
        return False
    writer._Writer__chunk_indices = PackedChunkIndexes()
    return True
