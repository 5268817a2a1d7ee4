"""Nearest-neighbour search over packed binary codes, by Hamming distance (thesis ch. 6.2.1).

A binary descriptor (DrosoNet's tags O, :mod:`service.vpr.techniques.droso_tags`) is stored packed,
8 bits to a byte (``np.packbits``, big-endian bit order), each row padded with zero bytes to a
multiple of 8 bytes so that it is a whole number of 64-bit words. Padding bits are zero in every
code, so they never add to a distance.

One small protocol, :class:`BinarySearch`, with three implementations:

- :class:`ExactSearch`: every distance, by a compiled popcount kernel (numba, LLVM ``ctpop`` on
  64-bit words, no temporaries); gives the full (Q, N) distance matrix as well as the top-k.
- :class:`FaissFlat`: faiss-cpu's ``IndexBinaryFlat``, also exact (used to check ours).
- :class:`FaissHNSW`: faiss-cpu's ``IndexBinaryHNSW``, approximate, for maps too large to scan per
  query; its recall against exact search is measured in ``benchmarks/map_scale.py``.

Ties: the exact top-k is ordered by (distance, place index); faiss's own order among equal
distances is not specified, so comparisons with it are made on distances.
"""
from __future__ import annotations

from typing import Protocol

import numpy as np
from numba import njit
from numba.core import types
from numba.extending import intrinsic

SEARCH_KINDS = ("exact", "faiss_flat", "hnsw")


def packed_width(n_bits: int) -> int:
    """Bytes per packed code of ``n_bits`` bits: whole 64-bit words."""
    return -(-n_bits // 64) * 8


def pack_bits(bits: np.ndarray) -> np.ndarray:
    """(..., n_bits) array of 0/1 -> (..., packed_width(n_bits)) uint8, zero-padded (see module doc)."""
    bits = np.asarray(bits)
    n_bits = bits.shape[-1]
    packed = np.packbits(bits.astype(bool, copy=False), axis=-1)
    pad = packed_width(n_bits) - packed.shape[-1]
    if pad:
        packed = np.concatenate([packed, np.zeros((*packed.shape[:-1], pad), np.uint8)], axis=-1)
    return np.ascontiguousarray(packed)


@intrinsic
def _popcount(typingctx, x):
    """LLVM's ``ctpop`` on a uint64 (one POPCNT instruction on x86-64)."""
    sig = types.uint64(types.uint64)

    def codegen(context, builder, signature, args):
        return builder.ctpop(args[0])

    return sig, codegen


@njit(cache=True, nogil=True, boundscheck=False)
def _hamming(q, refs, out):
    """out[i, n] = popcount(q[i] xor refs[n]) over 64-bit words; q (Q, W), refs (N, W) uint64."""
    nq, w = q.shape
    for n in range(refs.shape[0]):
        r = refs[n]
        for i in range(nq):
            qi = q[i]
            acc = np.uint64(0)
            for k in range(w):
                acc += _popcount(qi[k] ^ r[k])
            out[i, n] = np.int32(acc)
    return out


def _words(codes: np.ndarray) -> np.ndarray:
    codes = np.ascontiguousarray(codes, dtype=np.uint8)
    if codes.ndim != 2 or codes.shape[1] % 8:
        raise ValueError(f"packed codes must be (rows, a multiple of 8 bytes) uint8, got {codes.shape}")
    return codes.view(np.uint64)


def hamming(queries: np.ndarray, refs: np.ndarray, chunk: int = 8192) -> np.ndarray:
    """(Q, N) int32 Hamming distances between packed codes (rows of whole 64-bit words)."""
    q, r = _words(queries), _words(refs)
    if q.shape[1] != r.shape[1]:
        raise ValueError(f"queries have {q.shape[1] * 8} bytes per code, references {r.shape[1] * 8}")
    out = np.empty((q.shape[0], r.shape[0]), np.int32)
    for i in range(0, q.shape[0], chunk):
        _hamming(q[i:i + chunk], r, out[i:i + chunk])
    return out


def _topk_from_distances(dist: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k smallest per row, ordered by (distance, index): (Q, k) int32 distances, int64 indices."""
    k = min(k, dist.shape[1])
    # stable sort on a key that breaks ties by index: distance * N + index fits int64
    key = dist.astype(np.int64) * dist.shape[1] + np.arange(dist.shape[1])
    part = np.argpartition(key, k - 1, axis=1)[:, :k] if k < dist.shape[1] else np.tile(np.arange(k), (len(dist), 1))
    order = np.take_along_axis(key, part, axis=1).argsort(axis=1)
    idx = np.take_along_axis(part, order, axis=1)
    return np.take_along_axis(dist, idx, axis=1), idx.astype(np.int64)


class BinarySearch(Protocol):
    """Search over a fixed set of N packed codes (index = place id)."""

    kind: str

    @property
    def n(self) -> int: ...

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(Q, k) int32 distances and (Q, k) int64 place indices of the k nearest, nearest first."""

    def resident_bytes(self) -> int:
        """Bytes this search holds beyond the codes it was given (an index's graph, its copy)."""


class ExactSearch:
    """Every distance by the popcount kernel; the codes array is shared, not copied."""

    kind = "exact"

    def __init__(self, codes: np.ndarray) -> None:
        self.codes = np.ascontiguousarray(codes, dtype=np.uint8)
        _words(self.codes)

    @property
    def n(self) -> int:
        return int(self.codes.shape[0])

    def distances(self, queries: np.ndarray) -> np.ndarray:
        return hamming(queries, self.codes)

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        return _topk_from_distances(self.distances(queries), k)

    def resident_bytes(self) -> int:
        return 0


def _faiss():
    import faiss  # late: only maps that use an index pay for loading faiss

    return faiss


class FaissFlat:
    """faiss ``IndexBinaryFlat`` (exact; holds its own copy of the codes)."""

    kind = "faiss_flat"

    def __init__(self, codes: np.ndarray) -> None:
        codes = np.ascontiguousarray(codes, dtype=np.uint8)
        self.index = _faiss().IndexBinaryFlat(codes.shape[1] * 8)
        self.index.add(codes)

    @property
    def n(self) -> int:
        return int(self.index.ntotal)

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        d, i = self.index.search(np.ascontiguousarray(queries, dtype=np.uint8), min(k, self.n))
        return d.astype(np.int32), i.astype(np.int64)

    def resident_bytes(self) -> int:
        return self.n * self.index.code_size


class FaissHNSW:
    """faiss ``IndexBinaryHNSW``: a navigable small-world graph over the codes (approximate).

    ``m`` neighbours per node (2m on the base layer), ``ef_construction`` and ``ef_search`` the
    candidate-list sizes of building and searching (``ef_search`` is raised to k when smaller).
    """

    kind = "hnsw"

    def __init__(self, codes: np.ndarray | None, m: int = 16, ef_construction: int = 40, ef_search: int = 64,
                 index=None) -> None:
        self.m, self.ef_search = int(m), int(ef_search)
        if index is not None:  # a deserialised index (see from_bytes)
            self.index = index
            return
        codes = np.ascontiguousarray(codes, dtype=np.uint8)
        self.index = _faiss().IndexBinaryHNSW(codes.shape[1] * 8, self.m)
        self.index.hnsw.efConstruction = int(ef_construction)
        self.index.add(codes)

    def to_bytes(self) -> np.ndarray:
        """faiss's serialisation of the whole index (graph and codes) as a uint8 array."""
        return _faiss().serialize_index_binary(self.index)

    @classmethod
    def from_bytes(cls, blob: np.ndarray, ef_search: int = 64) -> "FaissHNSW":
        """The index :meth:`to_bytes` wrote; ValueError when the bytes are not a binary HNSW index."""
        faiss = _faiss()
        try:
            index = faiss.deserialize_index_binary(np.ascontiguousarray(blob, dtype=np.uint8))
        except RuntimeError as exc:
            raise ValueError(f"not a faiss binary index ({str(exc).splitlines()[0]})") from None
        if not isinstance(index, faiss.IndexBinaryHNSW):
            raise ValueError(f"expected a faiss IndexBinaryHNSW, got {type(index).__name__}")
        return cls(None, m=index.hnsw.nb_neighbors(1), ef_search=ef_search, index=index)

    @property
    def n(self) -> int:
        return int(self.index.ntotal)

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        k = min(k, self.n)
        self.index.hnsw.efSearch = max(self.ef_search, k)
        d, i = self.index.search(np.ascontiguousarray(queries, dtype=np.uint8), k)
        return d.astype(np.int32), i.astype(np.int64)

    def add(self, codes: np.ndarray) -> None:
        """Append codes (places n, n + 1, ...) to the graph."""
        self.index.add(np.ascontiguousarray(codes, dtype=np.uint8))

    def codes_view(self) -> np.ndarray:
        """(N, bytes) uint8 view of the codes inside the index's storage (no copy; lives as long as
        the index)."""
        faiss = _faiss()
        flat = faiss.downcast_IndexBinary(self.index.storage)
        size = self.n * self.index.code_size
        return faiss.rev_swig_ptr(flat.xb.data(), size).reshape(self.n, self.index.code_size)

    def resident_bytes(self) -> int:
        # its storage (a flat copy of the codes) plus the graph: one int32 neighbour id per link
        hnsw = self.index.hnsw
        graph = 4 * hnsw.neighbors.size() + 8 * hnsw.offsets.size() + 4 * hnsw.levels.size()
        return self.n * self.index.code_size + graph


def make_search(kind: str, codes: np.ndarray, **options) -> BinarySearch:
    """A search of ``kind`` (:data:`SEARCH_KINDS`) over ``codes``."""
    if kind == "exact":
        return ExactSearch(codes)
    if kind == "faiss_flat":
        return FaissFlat(codes)
    if kind == "hnsw":
        return FaissHNSW(codes, **options)
    raise ValueError(f"search kind must be one of {SEARCH_KINDS}, got {kind!r}")
