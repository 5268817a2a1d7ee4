"""The one protocol every VPR technique follows.

Thesis ch. 2.1: a technique maps a query to its similarity to every place.

A technique is *fitted* on a map's reference traversal (N images, one per place, index = place id)
and then *scores* a query image as a similarity vector of length N, higher = more similar. The
sequence layer (thesis ch. 5) only ever sees those vectors, so it never cares which technique made
them.

Two halves make timing honest (thesis ch. 4.3.2 counts pre-processing in the inference time):
``encode`` turns an image into the technique's query representation (pre-processing included) and
``match`` turns that representation into the similarity vector. ``score = match(encode(image))``.

Facts about a technique live on its class, and everything else (store, jobs, API, dashboard) reads
them from there: ``params_spec`` (each constructor parameter's default and accepted values, checked
by :meth:`Technique.check_params` without building anything), ``seeded``, ``fit_weight`` (relative
fitting cost), ``needs_user_file`` (a technique that needs a file the user supplies, such as a CNN's
weights, cannot be trained from a map upload alone) and ``input_spec()`` (the image it reads:
grayscale or colour, its working size, whether it must see the full-resolution decode).

Persistence: ``state()`` returns the arrays and JSON-able parameters that rebuild a fitted technique
with ``from_state``; :mod:`service.vpr.artifacts` writes them as safetensors plus a JSON manifest
(never pickle).
"""
from __future__ import annotations

import abc
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Sequence

import numpy as np

from ..candidates import Candidates
from ..images import ImageInput, check_image


class NotFittedError(RuntimeError):
    """A technique was asked to score before it was fitted or loaded."""


@dataclass(frozen=True)
class Param:
    """One constructor parameter of a technique: its default and the values it accepts.

    ``kind`` is ``int``, ``float``, ``bool``, ``str`` or ``list``; ``low``/``high`` bound numbers
    (inclusive) and list lengths; ``choices`` lists the accepted strings; ``optional`` lets ``None``
    through; ``check`` validates what the type test cannot (e.g. the shape of a list) and raises
    ``ValueError``. A ``default`` of ``REQUIRED`` makes the parameter mandatory.
    """

    default: Any
    kind: type
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] | None = None
    optional: bool = False
    check: Callable[[Any], None] | None = None

    def validate(self, name: str, value: Any) -> Any:
        """``value`` if acceptable (an int for a float parameter becomes a float), else ValueError."""
        if value is None:
            if self.optional:
                return None
            raise ValueError(f"{name} may not be null")
        ok = isinstance(value, self.kind) and not (self.kind is not bool and isinstance(value, bool))
        if self.kind is float and isinstance(value, int) and not isinstance(value, bool):
            value, ok = float(value), True
        if self.kind is list and isinstance(value, tuple):
            value, ok = list(value), True
        if not ok:
            raise ValueError(f"{name} must be {self.kind.__name__}, got {type(value).__name__} {value!r}")
        if self.kind is float and not math.isfinite(value):
            raise ValueError(f"{name} must be a finite number, got {value!r}")
        size = len(value) if self.kind in (list, str) else value
        if self.kind is not bool and self.low is not None and size < self.low:
            what = "length " if self.kind in (list, str) else ""
            raise ValueError(f"{name} {what}must be >= {self.low:g}, got {size!r}")
        if self.kind is not bool and self.high is not None and size > self.high:
            what = "length " if self.kind in (list, str) else ""
            raise ValueError(f"{name} {what}must be <= {self.high:g}, got {size!r}")
        if self.choices is not None and value not in self.choices:
            raise ValueError(f"{name} must be one of {list(self.choices)}, got {value!r}")
        if self.check is not None:
            self.check(value)
        return value


#: The default of a parameter that has none (the caller must give it).
REQUIRED: Any = Ellipsis

#: How a descriptor technique may store its reference descriptors (float16: half the memory).
REFERENCE_DTYPES = ("float32", "float16")

#: A seed parameter, the same on every seeded technique.
SEED = Param(0, int, 0, 2**31 - 1)


class Technique(abc.ABC):
    """Fit on references, score a query -> similarity vector of length N (higher = more similar)."""

    name: ClassVar[str]
    #: bumped when the meaning of a technique's stored arrays changes; checked on load
    format_version: ClassVar[int] = 1
    #: True for techniques whose constructor takes a ``seed`` (random initialisation, training)
    seeded: ClassVar[bool] = False
    #: every constructor parameter with its default and bounds (the constructor's signature agrees)
    params_spec: ClassVar[Mapping[str, Param]] = {}
    #: relative cost of fitting, used to spread a training's progress over its techniques
    fit_weight: ClassVar[float] = 1.0
    #: needs a file the user supplies (a CNN's weights): cannot be trained from a map upload alone
    needs_user_file: ClassVar[bool] = False
    #: its map is one descriptor per place, so places can be appended without refitting (:meth:`extend`)
    appendable: ClassVar[bool] = False
    #: :meth:`score_batch` gives each query exactly (bit for bit) what :meth:`score` gives it alone,
    #: so a server may score the frames of several robots together (dynamic batching) without changing
    #: an answer. False where a batched GEMM rounds differently from the single query's (HOG, CNNs).
    batch_exact: ClassVar[bool] = False
    #: the image the technique reads (instances whose parameters change it override input_spec)
    input: ClassVar[ImageInput] = ImageInput()

    @classmethod
    def check_params(cls, params: Mapping[str, Any] | None) -> dict[str, Any]:
        """The complete constructor parameters: the defaults with ``params`` on top, every value
        checked against :attr:`params_spec`, without building the technique. ValueError naming an
        unknown parameter or a value out of range."""
        params = dict(params or {})
        unknown = sorted(set(params) - set(cls.params_spec))
        if unknown:
            raise ValueError(f"{cls.name}: unknown parameter(s) {', '.join(unknown)} "
                             f"(known: {', '.join(cls.params_spec) or 'none'})")
        out = {}
        for key, spec in cls.params_spec.items():
            if key not in params and spec.default is REQUIRED:
                raise ValueError(f"{cls.name}: parameter {key} is required")
            try:
                out[key] = spec.validate(key, params[key]) if key in params else spec.default
            except ValueError as exc:
                raise ValueError(f"{cls.name}: {exc}") from None
        return out

    def input_spec(self) -> ImageInput:
        """What this technique reads from an image (its class's :attr:`input` unless its parameters
        change it)."""
        return type(self).input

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

    def extend(self, references: Sequence[np.ndarray], progress=None) -> "Technique":
        """Append places to a fitted map, in place: the new references become places
        ``n_places .. n_places + len(references) - 1``; returns self. Only techniques whose map is one
        descriptor per place (:attr:`appendable`) can; the result equals fitting on all references
        at once. Others raise :class:`NotImplementedError` (their map must be trained again)."""
        self.n_places  # raises NotFittedError
        if not self.appendable:
            raise NotImplementedError(f"{self.name} cannot append places: its map must be trained again")
        if len(references) < 1:
            raise ValueError(f"{self.name}: nothing to append")
        refs = [check_image(im, f"reference {self.n_places + i}") for i, im in enumerate(references)]
        self._extend(refs, progress)
        self._n_places = self.n_places + len(refs)
        return self

    def _extend(self, references: list[np.ndarray], progress) -> None:
        raise NotImplementedError

    def extend_from(self, base: "Technique", references: Sequence[np.ndarray], progress=None) -> "Technique":
        """Become ``base`` (a fitted technique of this class with these parameters, e.g. the model
        of the version a new one extends) grown by ``references`` (:meth:`extend`): places
        ``0 .. base.n_places - 1`` are the base's, the new references follow; returns self.
        ``base`` is grown in place on the way (pass a copy to keep it)."""
        if type(base) is not type(self) or base.params() != self.params():
            raise ValueError(f"{self.name}: cannot grow from a {base.name} fitted with other parameters")
        base.extend(references, progress=progress)
        self._load_arrays(base.arrays(), base.n_places)
        self._n_places = base.n_places
        return self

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

    def score_candidates(self, image: np.ndarray, m: int) -> Candidates:
        """The query's ``m`` best places with its vector's statistics (:class:`Candidates`): what a
        sequence method keeping candidate sets reads of a frame (``SICCore.candidates``), a few KB
        instead of N floats. Here the exact reduction of :meth:`score`; a technique with an index
        answers from the index without the N values."""
        return Candidates.from_vector(self.score(image), m)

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

    def resident_bytes(self) -> int:
        """Bytes the fitted technique holds in memory to score (its state, plus any index or cache a
        technique keeps beside it, which such techniques add)."""
        return self.nbytes()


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
