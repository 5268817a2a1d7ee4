"""The one protocol every VPR technique follows (ALGORITHMS.md, "Conventions").

A technique is *fitted* on a map's reference traversal (N images, one per place, index = place id)
and then *scores* a query image as a similarity vector of length N, higher = more similar. The
sequence layer (thesis ch. 5) only ever sees those vectors, so it never cares which technique made
them.

Two halves make timing honest (thesis ch. 4.3.2 counts pre-processing in the inference time):
``encode`` turns an image into the technique's query representation (pre-processing included) and
``match`` turns that representation into the similarity vector. ``score = match(encode(image))``.

Persistence: ``state()`` returns the arrays and JSON-able parameters that rebuild a fitted technique
with ``from_state``; :mod:`service.vpr.artifacts` writes them as safetensors plus a JSON manifest
(never pickle).
"""
from __future__ import annotations

import abc
from typing import Any, ClassVar, Sequence

import numpy as np

from ..images import check_image


class NotFittedError(RuntimeError):
    """A technique was asked to score before it was fitted or loaded."""


class Technique(abc.ABC):
    """Fit on references, score a query -> similarity vector of length N (higher = more similar)."""

    name: ClassVar[str]
    #: bumped when the meaning of a technique's stored arrays changes; checked on load
    format_version: ClassVar[int] = 1
    #: True for techniques whose constructor takes a ``seed`` (random initialisation, training)
    seeded: ClassVar[bool] = False

    def __init__(self) -> None:
        self._n_places: int | None = None

    # -- fitting -------------------------------------------------------------------------------
    def fit(self, references: Sequence[np.ndarray], progress=None) -> "Technique":
        """Build the technique's map from the reference images; returns self.

        ``progress(fraction, message)``, if given, is called as the work advances (fraction in [0, 1]);
        an exception it raises aborts the fit (that is how a job is cancelled).
        """
        if len(references) < 2:
            raise ValueError(f"{self.name}: a map needs at least 2 reference images, got {len(references)}")
        refs = [check_image(im, f"reference {i}") for i, im in enumerate(references)]
        self._fit(refs, progress)
        self._n_places = len(refs)
        return self

    @abc.abstractmethod
    def _fit(self, references: list[np.ndarray], progress) -> None: ...

    @property
    def n_places(self) -> int:
        if self._n_places is None:
            raise NotFittedError(f"{self.name} is not fitted")
        return self._n_places

    @property
    def fitted(self) -> bool:
        return self._n_places is not None

    # -- scoring -------------------------------------------------------------------------------
    def encode(self, image: np.ndarray) -> Any:
        """The query representation of one image (pre-processing included)."""
        return self.encode_batch([image])[0]

    @abc.abstractmethod
    def encode_batch(self, images: Sequence[np.ndarray]) -> Any:
        """Query representations of several images (an array whose first axis is the image)."""

    @abc.abstractmethod
    def match_batch(self, encoded: Any) -> np.ndarray:
        """(Q, N) float32 similarities of encoded queries against the map."""

    def match(self, encoded: Any) -> np.ndarray:
        return self.match_batch(encoded[None] if isinstance(encoded, np.ndarray) else [encoded])[0]

    def score(self, image: np.ndarray) -> np.ndarray:
        """(N,) float32 similarity of one query image to every place of the map."""
        self.n_places  # raises NotFittedError early
        return self.match(self.encode(check_image(image, "query")))

    def score_batch(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """(Q, N) float32 similarities of several query images."""
        self.n_places
        images = [check_image(im, f"query {i}") for i, im in enumerate(images)]
        return self.match_batch(self.encode_batch(images))

    # -- persistence ---------------------------------------------------------------------------
    @abc.abstractmethod
    def params(self) -> dict[str, Any]:
        """JSON-able constructor parameters."""

    @abc.abstractmethod
    def arrays(self) -> dict[str, np.ndarray]:
        """The fitted state as named numpy arrays."""

    @classmethod
    def from_state(cls, params: dict[str, Any], arrays: dict[str, np.ndarray], n_places: int) -> "Technique":
        tech = cls(**params)
        tech._load_arrays(arrays, n_places)
        tech._n_places = n_places
        return tech

    @abc.abstractmethod
    def _load_arrays(self, arrays: dict[str, np.ndarray], n_places: int) -> None:
        """Restore fitted state; raise ValueError when an array is missing or has a wrong shape."""

    def nbytes(self) -> int:
        """Size of the fitted state (what a model file stores)."""
        return int(sum(a.nbytes for a in self.arrays().values()))


def require(arrays: dict[str, np.ndarray], name: str, shape: tuple[int | None, ...], dtype) -> np.ndarray:
    """Fetch ``arrays[name]`` checking its shape (None = any) and dtype; ValueError otherwise."""
    if name not in arrays:
        raise ValueError(f"model state lacks the array '{name}'")
    arr = arrays[name]
    if arr.dtype != np.dtype(dtype):
        raise ValueError(f"array '{name}' has dtype {arr.dtype}, expected {np.dtype(dtype)}")
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        raise ValueError(f"array '{name}' has shape {arr.shape}, expected {shape}")
    return arr


def as_similarity(values: np.ndarray) -> np.ndarray:
    """float32, C-contiguous copy of a similarity matrix or vector."""
    return np.ascontiguousarray(values, dtype=np.float32)
