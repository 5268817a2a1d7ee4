"""Training a map version's techniques: building them from validated parameters, fitting them
(here or through a caller's :data:`FitFunction`), and reporting progress as one overall fraction."""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from ..vpr.techniques import Technique, check_trainable, make_technique, technique_class
from .errors import InvalidParameters

ProgressCallback = Callable[[float, str, str], None]
"""``progress(fraction, stage, message)``: fraction of the whole training in [0, 1]; stage is
``"references"``, ``"fit:<technique>"``, ``"commit"`` or ``"ready"``. An exception raised by the
callback cancels the training."""
FitFunction = Callable[[Technique, Sequence[np.ndarray], Callable[[float, str], None]], None]
"""``fit(technique, references, progress)``: fits the technique in place, as ``technique.fit(references,
progress=progress)`` does (the default). A caller may train elsewhere, e.g. :mod:`service.jobs.ray_executor`
fans a DrosoNet ensemble's nets out to a cluster; the store saves the result the same way."""

REFERENCES_SHARE = 0.02  # of the progress bar: decoding the references
COMMIT_SHARE = 0.02  # of the progress bar: writing the manifest


class ProgressReporter:
    """Calls the user's progress callback and remembers an exception it raised (= cancellation)."""

    def __init__(self, callback: ProgressCallback | None) -> None:
        self._callback = callback
        self._raised: BaseException | None = None

    def __call__(self, fraction: float, stage: str, message: str) -> None:
        if self._callback is None:
            return
        try:
            self._callback(min(max(float(fraction), 0.0), 1.0), stage, message)
        except BaseException as exc:
            self._raised = exc
            raise

    def raised(self, exc: BaseException) -> bool:
        """Whether ``exc`` is (or was caused by) an exception the callback raised."""
        seen: BaseException | None = exc
        while seen is not None:
            if seen is self._raised:
                return True
            seen = seen.__cause__ or seen.__context__
        return False


def fit_here(technique: Technique, references: Sequence[np.ndarray], progress: Callable[[float, str], None]) -> None:
    """The default :data:`FitFunction`: fit in this process."""
    technique.fit(references, progress=progress)


def technique_progress(
    report: ProgressReporter, stage: str, start: float, share: float
) -> Callable[[float, str], None]:
    """Adapt a technique's ``progress(fraction, message)`` calls to the store's overall fraction."""
    def adapter(fraction: float, message: str) -> None:
        report(start + share * min(max(float(fraction), 0.0), 1.0), stage, message)

    return adapter


def build_techniques(
    names: Sequence[str], params: Mapping[str, Mapping[str, Any]] | None, seed: int
) -> dict[str, Technique]:
    """Unfitted techniques, validated before any state changes; InvalidParameters otherwise."""
    if isinstance(names, str):
        names = [names]
    names = list(names)
    if not names:
        raise InvalidParameters("no technique to train")
    params = dict(params or {})
    for name, p in params.items():
        if not isinstance(p, Mapping):
            raise InvalidParameters(f"{name}: parameters must be a mapping, got {type(p).__name__}")
    try:
        check_trainable(names, {k: dict(v) for k, v in params.items()}, user_files=True)
    except ValueError as err:
        raise InvalidParameters(str(err)) from err
    out: dict[str, Technique] = {}
    for name in names:
        kwargs = dict(params.get(name) or {})
        if "seed" not in kwargs and technique_class(name).seeded:
            kwargs["seed"] = seed
        try:
            out[name] = make_technique(name, **kwargs)
        except (TypeError, ValueError) as err:
            raise InvalidParameters(f"{name}: invalid parameters {kwargs}: {err}") from err
    return out


def describe(exc: BaseException) -> str:
    text = str(exc)
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__
