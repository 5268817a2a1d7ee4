"""The DrosoNet family as techniques: DrosoNet, Voting, RegionDrosoNet and FlyNet.

- ``drosonet`` (thesis ch. 3.1.1): one net on the whole 64x32 image; its logits are the similarity.
- ``voting`` (ch. 3.1.2, Eq. 3.1-3.6): n = 32 nets on the whole image; each net's softmax keeps only
  a window of radius r = 50% of N around its own best place; the sum is the similarity.
- ``region_drosonet`` (ch. 4, Eq. 4.1-4.5): Z = 2 nets on each of the P = 41 regions of the grids
  [(1,1), (1,4), (4,1), (2,4), (4,2), (4,4)]; top-K (K = 20) voting of the 82 softmax vectors.
- ``flynet`` (Chancan et al. 2020, the thesis's baseline): one net with 64 hidden units, float weights.

The batched engine is :class:`service.vpr.drosonet.DrosoEnsemble`; these classes only choose its
layout, the inputs (whole image or regions) and the vote.
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Sequence

import numpy as np
import torch

from .. import _kernels, votes
from ..drosonet import DEFAULT_SCHEDULE, DrosoEnsemble, TrainSchedule, indices_digest
from ..images import DROSO_SIZE, REGION_GRIDS, ImageInput, RegionLayout, check_image, droso_input
from .base import SEED, Param, Technique


def _chunks(items, size: int) -> list:
    return [items[i:i + size] for i in range(0, len(items), size)]


def parallel_map(fn, chunks: list) -> list:
    """``[fn(c) for c in chunks]`` on ``VPRLOC_THREADS`` (default: all cores) threads.

    Batch work is parallelised here, over chunks of queries, rather than inside torch's intra-op pool:
    on a busy 2-core machine torch's pool was 10x slower than one thread per chunk (582 against 57
    queries/s for the same batch), so callers should keep ``torch.set_num_threads(1)``.
    """
    workers = min(len(chunks), int(os.environ.get("VPRLOC_THREADS", os.cpu_count() or 1)))
    if workers <= 1:
        return [fn(c) for c in chunks]
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(fn, chunks))


def softmax(logits: np.ndarray) -> np.ndarray:
    """Row-wise softmax over the last axis, float32; the same result per row for any batch shape.

    torch's vectorised kernel (0.05 ms for an (82, 1000) array, against 0.12 ms for NumPy's); it runs on
    the calling thread when ``torch.set_num_threads(1)``, as the CLI and the server set it.
    """
    return torch.softmax(torch.from_numpy(logits), dim=-1).numpy()


def _family_params(hidden: int, n_nets: int | None, quantize: bool) -> dict[str, Param]:
    """The constructor parameters every DrosoNet-family technique shares, with its own defaults."""
    spec = {
        "seed": SEED,
        "hidden": Param(hidden, int, 8, 4096),
        "n_nets": Param(n_nets, int, 1, 256),
        "centering": Param(False, bool),
        "epochs": Param(DEFAULT_SCHEDULE.epochs, int, 1, 1_000_000),  # CPU time only; jobs have a timeout
        "lr": Param(DEFAULT_SCHEDULE.lr, float, 1e-7, 10.0),
        "batch_size": Param(None, int, 1, 10_000_000, optional=True),
        "quantize": Param(quantize, bool),
        "indices_sha": Param(None, str, 16, 16, optional=True),  # drosonet.indices_digest; checked on load
    }
    if n_nets is None:
        del spec["n_nets"]
    return spec


def _check_grids(grids: list) -> None:
    for grid in grids:
        if (not isinstance(grid, (list, tuple)) or len(grid) != 2
                or any(isinstance(v, bool) or v not in (1, 2, 4) for v in grid)):
            raise ValueError(f"grids: each grid is [rows, cols] with rows and cols 1, 2 or 4, got {grid!r}")


class _DrosoFamily(Technique):
    """Shared plumbing: build the ensemble, train it, persist it; subclasses define the vote."""

    seeded = True
    batch_exact = True  # the batch kernels' integer logits and votes equal the single frame's (service/vpr/cpu.py)
    fit_weight = 2.0
    input = ImageInput(size=DROSO_SIZE)  # a 64x32 grayscale image (ch. 3.1.1)
    n_nets_default: int = 1
    hidden_default: int = 192
    quantize_default: bool = True
    params_spec = _family_params(hidden=192, n_nets=1, quantize=True)

    def __init__(
        self,
        seed: int = 0,
        hidden: int | None = None,
        n_nets: int | None = None,
        centering: bool = False,
        epochs: int = DEFAULT_SCHEDULE.epochs,
        lr: float = DEFAULT_SCHEDULE.lr,
        batch_size: int | None = None,
        quantize: bool | None = None,
        indices_sha: str | None = None,
    ) -> None:
        super().__init__()
        self.seed = int(seed)
        self.hidden = int(hidden or self.hidden_default)
        self.n_nets = int(n_nets or self.n_nets_default)
        self.centering = bool(centering)
        self.schedule = TrainSchedule(epochs=int(epochs), lr=float(lr), batch_size=batch_size)
        self.quantize = self.quantize_default if quantize is None else bool(quantize)
        self.ensemble = DrosoEnsemble(
            self._region_of_net(), self._n_slots(), hidden=self.hidden, fan_in=round(0.1 * 2048),
            seed=self.seed, quantize=self.quantize, centering=self.centering,
        )
        digest = indices_digest(self.ensemble.idx)
        if indices_sha is not None and indices_sha != digest:
            raise ValueError(
                f"the projection matrices regenerated from seed {self.seed} do not match the model's "
                f"checksum ({digest} != {indices_sha}): the model was made by an incompatible build"
            )
        self.indices_sha = digest

    # layout ----------------------------------------------------------------------------------
    def _region_of_net(self) -> np.ndarray:
        return np.zeros(self.n_nets, dtype=np.int64)

    def _n_slots(self) -> int:
        return 1

    def _inputs(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """(Q, P, 2048) uint8 network inputs."""
        return np.stack([droso_input(im)[None] for im in images])

    # vote ------------------------------------------------------------------------------------
    def _vote(self, logits: np.ndarray) -> np.ndarray:
        """(T, N) logits of one query -> (N,) similarity."""
        return logits[0]

    def _vote_batch(self, logits: np.ndarray) -> np.ndarray:
        return logits[:, 0]

    # Technique protocol ----------------------------------------------------------------------
    def _fit(self, references: list[np.ndarray], progress) -> None:
        x = self._inputs(references)
        self.ensemble.fit(x, self.schedule, progress=progress)

    def encode_batch(self, images: Sequence[np.ndarray]) -> np.ndarray:
        return np.concatenate(parallel_map(self._inputs, _chunks(list(images), 32)))

    def match(self, encoded: np.ndarray) -> np.ndarray:
        return np.asarray(self._vote(self.ensemble.logits(encoded)), dtype=np.float32)

    def _match_block(self, block: np.ndarray) -> np.ndarray:
        """(Q, N) float32 similarities of a block of encoded queries, on the calling thread."""
        return np.asarray(self._vote_batch(self.ensemble.logits_batch(block)), dtype=np.float32)

    def match_batch(self, encoded: np.ndarray, chunk: int = 128) -> np.ndarray:
        """Chunks of queries in parallel threads (the int8 GEMMs and kernels release the GIL)."""
        return np.concatenate(parallel_map(self._match_block, _chunks(encoded, chunk)))

    def score_batch(self, images: Sequence[np.ndarray], chunk: int = 64) -> np.ndarray:
        """Each thread takes a chunk of images through pre-processing and matching in one go (better
        for the caches, and no thread waits for the whole batch to be pre-processed)."""
        self.n_places  # raises NotFittedError early
        images = [check_image(im, f"query {i}") for i, im in enumerate(images)]
        return np.concatenate(parallel_map(lambda c: self._match_block(self._inputs(c)), _chunks(images, chunk)))

    def params(self) -> dict[str, Any]:
        return {
            "seed": self.seed, "hidden": self.hidden, "n_nets": self.n_nets, "centering": self.centering,
            "epochs": self.schedule.epochs, "lr": self.schedule.lr, "batch_size": self.schedule.batch_size,
            "quantize": self.quantize, "indices_sha": self.indices_sha,
        }

    def arrays(self) -> dict[str, np.ndarray]:
        return self.ensemble.arrays()

    def _load_arrays(self, arrays: dict[str, np.ndarray], n_places: int) -> None:
        self.ensemble.load_arrays(arrays, n_places)

    def resident_bytes(self) -> int:
        """The output layer (what the model file stores) and the projection indices H, which are
        regenerated from the seed, not stored. The batched encoder's dense int8 H (2048 x h per net:
        32 MB for RegionDrosoNet) is built only by batch scoring (training, evaluation) and is not
        counted: a server scores single frames through the compiled kernels."""
        return self.nbytes() + int(self.ensemble.idx.nbytes)


class DrosoNet(_DrosoFamily):
    """A single DrosoNet (ch. 3.1.1); similarity = its logits."""

    name = "drosonet"


class FlyNet(_DrosoFamily):
    """FlyNet (Chancan et al. 2020): the fly algorithm with 64 hidden units and float weights."""

    name = "flynet"
    hidden_default = 64
    quantize_default = False
    params_spec = _family_params(hidden=64, n_nets=1, quantize=False)


class Voting(_DrosoFamily):
    """n DrosoNets on the whole image with window voting (ch. 3.1.2, Eq. 3.1-3.6)."""

    name = "voting"
    fit_weight = 10.0
    n_nets_default = 32
    params_spec = {"window_fraction": Param(0.5, float, 0.0, 1.0), **_family_params(192, 32, True)}

    def __init__(self, window_fraction: float = 0.5, **kwargs) -> None:
        if not 0 <= window_fraction <= 1:
            raise ValueError(f"window_fraction must be in [0, 1], got {window_fraction}")
        self.window_fraction = float(window_fraction)
        super().__init__(**kwargs)

    def _radius(self) -> int:
        return int(round(self.window_fraction * self.n_places))

    def _vote(self, logits):
        return _kernels.window_vote(softmax(logits), self._radius(), np.empty(logits.shape[1], np.float64))

    def _vote_batch(self, logits):
        out = np.empty((logits.shape[0], logits.shape[2]), np.float64)
        return _kernels.window_vote_batch(softmax(logits), self._radius(), out)

    def params(self):
        return {**super().params(), "window_fraction": self.window_fraction}


#: RegionDrosoNet's vote (:mod:`service.vpr.votes`), chosen on the Nordland tuning block (places
#: 0..999, winter vs summer, tolerance 1) by ``benchmarks/tuning/vote.py`` on the nets of the default
#: schedule (``benchmarks/tuning/schedule.py``; results/tuning/{schedule,vote}.json), rule fixed
#: before the run: the largest R@1, within 0.005 of it the largest standard AUC. R@1 / VPR-Bench AUC
#: / standard AUC: softmax T=1 K=20 (the thesis) 0.471 / 0.817 / 0.385; softmax T=0.5 K=20 0.476 /
#: 0.842 / 0.401; Borda K=20 0.520 / 0.848 / 0.441; reciprocal rank K=50 offset 5 0.525 / 0.851 / 0.447
#: (the default); reciprocal K=20 offset 5 0.522 / 0.852 / 0.445. A rank vote reads only each net's
#: order, so a net whose softmax is flat counts as much as a peaked one.
VOTE_RULE = "reciprocal"
VOTE_TOP_K = 50
VOTE_OFFSET = 5.0
#: The softmax vote's temperature (used with ``vote="softmax"``; the thesis's is 1).
VOTE_TEMPERATURE = 0.5


class RegionDrosoNet(_DrosoFamily):
    """Z DrosoNets per image region, top-K voting (ch. 4, Eq. 4.1-4.5): 41 regions x 2 = 82 nets."""

    name = "region_drosonet"
    fit_weight = 20.0
    # the 256x128 mosaic whose 4x4 cells are the finest regions (see service.vpr.images.mosaic)
    input = ImageInput(size=(4 * DROSO_SIZE[0], 4 * DROSO_SIZE[1]))
    params_spec = {
        "grids": Param([list(g) for g in REGION_GRIDS], list, 1, 16, check=_check_grids),
        "nets_per_region": Param(2, int, 1, 16),
        "top_k": Param(VOTE_TOP_K, int, 1, 100_000),
        "vote_temperature": Param(VOTE_TEMPERATURE, float, 0.01, 100.0),
        "vote": Param(VOTE_RULE, str, choices=votes.RULES),
        "vote_offset": Param(VOTE_OFFSET, float, 0.0, 1e6),
        **_family_params(192, None, True),
    }
    #: the thesis's RegionDrosoNet (ch. 4, Eq. 4.3-4.5; training ch. 3.2.1 / 4.3.4): every grid of
    #: Eq. 4.5, Z = 2 nets per region, top-K = 20, the plain softmax vote (temperature 1), Adam lr 1e-3
    #: x 200 full-batch epochs; ``make_technique("region_drosonet", **THESIS_PARAMS)``
    THESIS_PARAMS: dict[str, Any] = {
        "grids": [list(g) for g in REGION_GRIDS], "nets_per_region": 2, "top_k": 20, "vote_temperature": 1.0,
        "vote": "softmax", "vote_offset": 0.0, "epochs": 200, "lr": 1e-3, "batch_size": None, "hidden": 192,
        "centering": False, "quantize": True,
    }

    def __init__(self, grids=REGION_GRIDS, nets_per_region: int = 2, top_k: int = VOTE_TOP_K,
                 vote_temperature: float = VOTE_TEMPERATURE, vote: str = VOTE_RULE, vote_offset: float = VOTE_OFFSET,
                 **kwargs) -> None:
        pairs = [tuple(int(v) for v in g) for g in grids]
        if any(len(g) != 2 for g in pairs):
            raise ValueError(f"grids must be (rows, cols) pairs, got {list(grids)!r}")
        self.layout = RegionLayout(tuple((g[0], g[1]) for g in pairs))
        if nets_per_region < 1:
            raise ValueError(f"nets_per_region must be >= 1, got {nets_per_region}")
        if top_k < 1:
            raise ValueError(f"top_k must be >= 1, got {top_k}")
        votes.check(vote, top_k, vote_temperature, vote_offset)
        self.vote = str(vote)
        self.vote_offset = float(vote_offset)
        self.nets_per_region = int(nets_per_region)
        self.top_k = int(top_k)
        self.vote_temperature = float(vote_temperature)
        kwargs["n_nets"] = self.layout.n_regions * self.nets_per_region
        super().__init__(**kwargs)

    def _region_of_net(self):
        return np.repeat(np.arange(self.layout.n_regions), self.nets_per_region)

    def _n_slots(self):
        return self.layout.n_regions

    def _inputs(self, images):
        return self.layout.regions_batch(images)

    def _tempered(self, logits: np.ndarray) -> np.ndarray:
        t = self.vote_temperature
        return logits if t == 1.0 else (logits / np.float32(t)).astype(np.float32)

    def _vote(self, logits):
        if self.vote != "softmax":
            return votes.rank_vote(logits, self.vote, self.top_k, self.vote_offset)
        return _kernels.topk_vote(softmax(self._tempered(logits)), self.top_k,
                                  np.empty(logits.shape[1], np.float64))

    def _vote_batch(self, logits):
        if self.vote != "softmax":
            return votes.rank_vote(logits, self.vote, self.top_k, self.vote_offset)
        out = np.empty((logits.shape[0], logits.shape[2]), np.float64)
        return _kernels.topk_vote_batch(softmax(self._tempered(logits)), self.top_k, out)

    # int8 ensembles (the default) vote from the exact integer logits, every stage fused per net
    def match(self, encoded: np.ndarray) -> np.ndarray:
        if not self.quantize:
            return super().match(encoded)
        if self.vote != "softmax":  # rank votes read the exact integer logits, fused per net
            return self.ensemble.rank_votes(encoded, self.top_k, self.vote, self.vote_offset).astype(np.float32)
        return self.ensemble.topk_votes(encoded, self.top_k, self.vote_temperature).astype(np.float32)

    def _match_block(self, block: np.ndarray) -> np.ndarray:
        if not self.quantize:
            return super()._match_block(block)
        if self.vote != "softmax":
            return self.ensemble.rank_votes_batch(block, self.top_k, self.vote, self.vote_offset).astype(np.float32)
        return self.ensemble.topk_votes_batch(block, self.top_k, self.vote_temperature).astype(np.float32)

    def params(self):
        p = super().params()
        p.pop("n_nets")
        return {**p, "grids": [list(g) for g in self.layout.grids], "nets_per_region": self.nets_per_region,
                "top_k": self.top_k, "vote_temperature": self.vote_temperature, "vote": self.vote,
                "vote_offset": self.vote_offset}
