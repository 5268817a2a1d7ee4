"""DrosoNet tags as a general image descriptor: binary codes O matched by Hamming distance (thesis ch. 6.2.1).

The thesis proposes (ch. 6.2.1, "DrosoNet as a general image encoder") to use the binary tag of a
DrosoNet (ch. 3.1.1, Fig. 3.1) as a compact image code: ``O = 1[x H >= the top-50% threshold]``,
with ``H`` the fixed random binary projection, needs no place-specific training, so a map is just
its references' codes and a new place is one more code.

Descriptor: the tags of RegionDrosoNet's layout (ch. 4, Eq. 4.1-4.5): ``nets_per_region`` (Z) random
projections on each of the P = 41 regions, h = 192 hidden units each, the top 50% set: Z x 41 x 192
bits (15 744 at Z = 2), packed 8 to a byte and padded to whole 64-bit words
(:func:`service.vpr.search.pack_bits`): 1 968 bytes per place at Z = 2. The projections, the regions
and the binarisation are :class:`service.vpr.drosonet.DrosoEnsemble`'s and
:class:`service.vpr.images.RegionLayout`'s, so the tags equal the codes O a RegionDrosoNet with the
same seed computes before its output layer.

Similarity: the number of agreeing bits, ``n_bits - Hamming(q, r)`` (higher = more similar).

Search (:mod:`service.vpr.search`): exact popcount over every place by default; ``search="hnsw"``, or
``"auto"`` on a map of at least ``index_threshold`` places, builds faiss's ``IndexBinaryHNSW``. With
the index, a query's similarity vector holds the true agreement of the ``candidates`` places the
index returns and, for every other place, the smallest of those (a place outside the candidates is,
were the index exact, no closer than any candidate). The index is stored with the map (faiss's
serialisation, array ``hnsw``) and read back on load, or built when absent; it takes over the codes'
storage, so they are held once in memory.

Centring (optional, as the family's ``centering``): ``F = (x - mu) H`` with ``mu`` the mean reference
input per region, a statistic of the map rather than training; stored as ``mu`` float16.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from .. import _kernels
from .. import search as _search
from ..candidates import Candidates
from ..drosonet import DrosoEnsemble, indices_digest
from ..images import DROSO_SIZE, REGION_GRIDS, ImageInput, RegionLayout, check_image
from .base import SEED, NotFittedError, Param, Technique, as_similarity, require
from .droso import _check_grids

SEARCH_MODES = ("auto", "exact", "hnsw")
#: below this many images, encode one by one with the compiled kernels (1.5 ms against 7 ms for one
#: image through the batched int8 GEMMs, measured at Z = 2)
SMALL_BATCH = 8
#: places whose exact agreement estimates a query vector's mean and std when the index answers
#: (``match_candidates``): 1024 x 1 968 bytes, about 0.7 ms of popcounts
STAT_SAMPLE = 1024
FAN_IN = round(0.1 * 2048)  # 10% of the 2048 inputs per column of H (ch. 3.1.1), as the family


class DrosoTags(Technique):
    """Untrained DrosoNet tags of 41 regions x Z projections, packed bits, Hamming similarity."""

    name = "droso_tags"
    appendable = True
    seeded = True
    fit_weight = 0.5  # one GEMM per region per place, no training
    input = ImageInput(size=(4 * DROSO_SIZE[0], 4 * DROSO_SIZE[1]))  # RegionDrosoNet's mosaic
    params_spec = {
        "seed": SEED,
        "grids": Param([list(g) for g in REGION_GRIDS], list, 1, 16, check=_check_grids),
        "nets_per_region": Param(2, int, 1, 16),
        "hidden": Param(192, int, 8, 4096),
        "centering": Param(False, bool),
        "search": Param("auto", str, choices=SEARCH_MODES),
        "index_threshold": Param(50_000, int, 2, 1 << 40),
        "candidates": Param(200, int, 1, 100_000),
        "hnsw_m": Param(16, int, 4, 128),
        "ef_search": Param(128, int, 1, 100_000),
        "indices_sha": Param(None, str, 16, 64, optional=True),
    }

    def __init__(
        self,
        seed: int = 0,
        grids=REGION_GRIDS,
        nets_per_region: int = 2,
        hidden: int = 192,
        centering: bool = False,
        search: str = "auto",
        index_threshold: int = 50_000,
        candidates: int = 200,
        hnsw_m: int = 16,
        ef_search: int = 128,
        indices_sha: str | None = None,
    ) -> None:
        super().__init__()
        if search not in SEARCH_MODES:
            raise ValueError(f"droso_tags: search must be one of {SEARCH_MODES}, got {search!r}")
        for key, value, low in (("nets_per_region", nets_per_region, 1), ("hidden", hidden, 8),
                                ("index_threshold", index_threshold, 2), ("candidates", candidates, 1),
                                ("hnsw_m", hnsw_m, 4), ("ef_search", ef_search, 1)):
            if int(value) < low:
                raise ValueError(f"droso_tags: {key} must be >= {low}, got {value}")
        self.seed = int(seed)
        self.layout = RegionLayout(tuple((int(g[0]), int(g[1])) for g in grids))
        self.nets_per_region = int(nets_per_region)
        self.hidden = int(hidden)
        self.centering = bool(centering)
        self.search_mode = search
        self.index_threshold = int(index_threshold)
        self.candidates = int(candidates)
        self.hnsw_m = int(hnsw_m)
        self.ef_search = int(ef_search)
        self.ensemble = DrosoEnsemble(
            np.repeat(np.arange(self.layout.n_regions), self.nets_per_region), self.layout.n_regions,
            hidden=self.hidden, fan_in=FAN_IN, seed=self.seed, quantize=False, centering=self.centering,
        )
        digest = indices_digest(self.ensemble.idx)
        if indices_sha is not None and indices_sha != digest:
            raise ValueError(
                f"the projection matrices regenerated from seed {self.seed} do not match the model's "
                f"checksum ({digest} != {indices_sha}): the model was made by an incompatible build"
            )
        self.indices_sha = digest
        self.n_bits = self.ensemble.n_nets * self.hidden
        self._codes: np.ndarray | None = None  # (N, packed_width(n_bits)) uint8
        self._search: _search.BinarySearch | None = None
        self._stored_bytes: int | None = None  # size of arrays(), cached (serialising an index is not free)
        self._sample: np.ndarray | None = None  # _stat_sample's codes
        self._sample_of: np.ndarray | None = None

    # -- encoding ------------------------------------------------------------------------------
    def encode_batch(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """(Q, packed_width(n_bits)) uint8 packed tags."""
        if len(images) == 0:
            return np.empty((0, _search.packed_width(self.n_bits)), np.uint8)
        if len(images) < SMALL_BATCH:
            return _search.pack_bits(np.stack([self._tags(x) for x in self.layout.regions_batch(images)]))
        out = []
        for i in range(0, len(images), 256):  # bounds the (chunk, T, h) int8 codes
            codes = self.ensemble.codes_batch(self.layout.regions_batch(images[i:i + 256])).numpy()
            out.append(_search.pack_bits(codes.reshape(len(codes), self.n_bits)))
        return np.concatenate(out)

    def _tags(self, x: np.ndarray) -> np.ndarray:
        """(n_bits,) uint8 tags of one (P, 2048) input by the compiled single-query kernels (the same
        codes as the batched GEMM path, without building its dense H)."""
        e = self.ensemble
        f = _kernels.project(x, e.region_of_net, e.idx, e.center, np.empty((e.n_nets, e.hidden), np.float32))
        return _kernels.binarize(f, e.n_active, np.empty((e.n_nets, e.hidden), np.uint8)).reshape(-1)

    # -- fitting -------------------------------------------------------------------------------
    def _fit(self, references: list[np.ndarray], progress) -> None:
        if self.centering:
            self.ensemble.mu = self._mean_input(references)
            self.ensemble._set_center()
        codes = np.empty((len(references), _search.packed_width(self.n_bits)), np.uint8)  # filled in place
        for i in range(0, len(references), 256):
            codes[i:i + 256] = self.encode_batch(references[i:i + 256])
            if progress is not None:
                done = min(i + 256, len(references))
                progress(done / len(references), f"{done}/{len(references)} references")
        self._install(codes)

    def _extend(self, references: list[np.ndarray], progress) -> None:
        """New places' tags appended. Centring keeps the base map's mean (the tags of the old places
        stay as they are; so does the equality with a fit on all references only without centring).
        With the index, the new codes are added to its graph; crossing ``index_threshold`` builds it."""
        new = np.concatenate([self.encode_batch(references[i:i + 256]) for i in range(0, len(references), 256)])
        codes, search = self._map()
        if isinstance(search, _search.FaissHNSW):
            search.add(new)
            self._codes = search.codes_view()  # the storage may have moved
            self._stored_bytes = None
        else:
            self._install(np.concatenate([codes, new]))
        if progress is not None:
            progress(1.0, f"{len(references)}/{len(references)} references appended")

    def _mean_input(self, references: list[np.ndarray]) -> np.ndarray:
        total = np.zeros((self.layout.n_regions, 2048), np.float64)
        for i in range(0, len(references), 256):
            total += self.layout.regions_batch(references[i:i + 256]).sum(axis=0, dtype=np.float64)
        return (total / len(references)).astype(np.float16)

    def uses_index(self, n_places: int) -> bool:
        """Whether a map of ``n_places`` is searched through the HNSW index."""
        return self.search_mode == "hnsw" or (self.search_mode == "auto" and n_places >= self.index_threshold)

    def _install(self, codes: np.ndarray) -> None:
        self._stored_bytes = None
        if self.uses_index(len(codes)):
            index = _search.FaissHNSW(codes, m=self.hnsw_m, ef_search=self.ef_search)
            self._search = index
            self._codes = index.codes_view()  # the index's own storage: the codes are held once
        else:
            self._codes = np.ascontiguousarray(codes)
            self._search = _search.ExactSearch(self._codes)

    # -- matching ------------------------------------------------------------------------------
    def _map(self) -> tuple[np.ndarray, _search.BinarySearch]:
        """The fitted codes and their search; NotFittedError before fitting or loading."""
        if self._codes is None or self._search is None:
            raise NotFittedError(f"{self.name} is not fitted")
        return self._codes, self._search

    def _check(self, encoded: Any) -> np.ndarray:
        q = np.asarray(encoded)
        width = self._map()[0].shape[1]
        if q.ndim != 2 or q.shape[1] != width or q.dtype != np.uint8:
            raise ValueError(f"droso_tags: encoded queries must be (Q, {width}) uint8, got {q.shape} {q.dtype}")
        return q

    def distances(self, encoded: Any) -> np.ndarray:
        """(Q, N) int32 Hamming distances to every place, exact (whatever the search mode)."""
        return _search.hamming(self._check(encoded), self._map()[0])

    def search(self, encoded: Any, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The k most similar places per query: ((Q, k) float32 agreeing bits, (Q, k) int64 places),
        best first, through the map's search (exact, or the index)."""
        dist, idx = self._map()[1].search(self._check(encoded), k)
        return (self.n_bits - dist).astype(np.float32), idx

    def match_batch(self, encoded: Any) -> np.ndarray:
        """(Q, N) agreeing bits; with the index, exact on its candidates and their minimum elsewhere."""
        q = self._check(encoded)
        codes, search = self._map()
        if isinstance(search, _search.ExactSearch):
            return as_similarity(self.n_bits - _search.hamming(q, codes))
        sims, idx = self.search(q, self.candidates)
        valid = idx >= 0  # faiss pads with -1 when it finds fewer than k
        out = np.empty((len(q), self.n_places), np.float32)
        for i in range(len(q)):
            out[i] = sims[i][valid[i]].min()
            out[i, idx[i][valid[i]]] = sims[i][valid[i]]
        return out

    def match_candidates(self, encoded: Any, m: int) -> Candidates:
        """One encoded query's ``m`` best places (:class:`Candidates`). Exact search: the exact
        reduction of its whole vector. With the index: the index's ``max(m, candidates)`` results
        with their true agreement, the floor their smallest, and the mean and std of the whole
        vector estimated on :data:`STAT_SAMPLE` evenly spaced places (exact popcounts), so no step
        reads all N codes."""
        q = self._check(np.asarray(encoded).reshape(1, -1))
        codes, search = self._map()
        if isinstance(search, _search.ExactSearch):
            return Candidates.from_vector(self.n_bits - _search.hamming(q, codes)[0], m)
        sims, idx = self.search(q, max(int(m), self.candidates))
        valid = idx[0] >= 0
        ids, vals = idx[0][valid], sims[0][valid]
        order = np.argsort(ids)
        sample = self._stat_sample()
        s = (self.n_bits - _search.hamming(q, sample)[0]).astype(np.float64)
        return Candidates(ids[order].astype(np.int64), np.ascontiguousarray(vals[order]), self.n_places,
                          float(s.mean()), float(s.std()), float(vals.min()))

    def score_candidates(self, image: np.ndarray, m: int) -> Candidates:
        self.n_places
        return self.match_candidates(self.encode(check_image(image, "query")), m)

    def _stat_sample(self) -> np.ndarray:
        """The codes of STAT_SAMPLE evenly spaced places (a contiguous copy, made once per map)."""
        codes = self._map()[0]
        if self._sample is None or self._sample_of is not codes:
            step = max(1, codes.shape[0] // STAT_SAMPLE)
            self._sample = np.ascontiguousarray(codes[::step][:STAT_SAMPLE])
            self._sample_of = codes
        return self._sample

    # -- persistence ---------------------------------------------------------------------------
    def params(self) -> dict[str, Any]:
        return {
            "seed": self.seed, "grids": [list(g) for g in self.layout.grids],
            "nets_per_region": self.nets_per_region, "hidden": self.hidden, "centering": self.centering,
            "search": self.search_mode, "index_threshold": self.index_threshold,
            "candidates": self.candidates, "hnsw_m": self.hnsw_m, "ef_search": self.ef_search,
            "indices_sha": self.indices_sha,
        }

    def arrays(self) -> dict[str, np.ndarray]:
        """``codes`` (N, bytes) uint8; with the index, also ``hnsw``, faiss's serialisation of it
        (it holds the codes again: the file is about twice the codes, the memory is not), so a load
        does not rebuild the graph (187 s at 100 000 places on one core)."""
        codes, search = self._map()
        out = {"codes": codes}
        if isinstance(search, _search.FaissHNSW):
            out["hnsw"] = search.to_bytes()
            self._stored_bytes = codes.nbytes + out["hnsw"].nbytes
        if self.centering:
            out["mu"] = self.ensemble.mu
        return out

    def _load_arrays(self, arrays: dict[str, np.ndarray], n_places: int) -> None:
        width = _search.packed_width(self.n_bits)
        codes = require(arrays, "codes", (n_places, width), np.uint8)
        if self.centering:
            self.ensemble.mu = np.ascontiguousarray(
                require(arrays, "mu", (self.layout.n_regions, 2048), np.float16))
            self.ensemble._set_center()
        blob = arrays.get("hnsw")
        if blob is not None and self.uses_index(n_places):
            index = _search.FaissHNSW.from_bytes(blob, ef_search=self.ef_search)
            view = index.codes_view() if index.n == n_places and index.index.code_size == width else None
            if view is None or not np.array_equal(view, codes):
                raise ValueError("array 'hnsw' does not index the model's codes")
            self._search, self._codes = index, view  # the index's storage: the codes are held once
        else:
            self._install(np.array(codes))  # a writable copy (safetensors hands out read-only buffers)

    def nbytes(self) -> int:
        if self._stored_bytes is None:
            self._stored_bytes = int(sum(a.nbytes for a in self.arrays().values()))
        return self._stored_bytes

    def resident_bytes(self) -> int:
        """The codes, the index's graph when there is one, the projection indices and the dense int8
        H the batched encoder builds on its first batch (41 x 2048 x Z*h bytes: 32 MB at Z = 2; counted
        from the start, so the figure does not change as the map is used)."""
        codes, search = self._map()
        extra = search.resident_bytes()
        if not isinstance(search, _search.ExactSearch):
            extra -= codes.nbytes  # the index's storage is the codes (counted once)
        mu = self.ensemble.mu.nbytes if self.centering else 0
        dense = self.ensemble.n_nets * self.hidden * 2048  # counted whether or not it is built yet
        return int(codes.nbytes + extra + mu + self.ensemble.idx.nbytes + dense)
