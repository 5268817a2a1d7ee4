"""Registry of the VPR techniques (thesis ch. 2.1.1 baselines, ch. 3-4 DrosoNet family), by the names
the CLI and the API use: the one list of them.

Each entry maps a method name to the module and class implementing :class:`~.base.Technique`; what
is known about a technique (parameters and their bounds, fit cost, whether it needs a user file, the
image it reads) is an attribute of its class. Modules are imported on first use so that, e.g., ONNX
Runtime is only loaded when a CNN is used.
"""
from __future__ import annotations

import importlib

from .base import NotFittedError, Param, Technique

_REGISTRY: dict[str, tuple[str, str]] = {
    "drosonet": ("service.vpr.techniques.droso", "DrosoNet"),
    "voting": ("service.vpr.techniques.droso", "Voting"),
    "region_drosonet": ("service.vpr.techniques.droso", "RegionDrosoNet"),
    "flynet": ("service.vpr.techniques.droso", "FlyNet"),
    "droso_tags": ("service.vpr.techniques.droso_tags", "DrosoTags"),
    "hog": ("service.vpr.techniques.hog", "HOG"),
    "cohog": ("service.vpr.techniques.cohog", "CoHOG"),
    "sad": ("service.vpr.techniques.sad", "SAD"),
    "cnn": ("service.vpr.techniques.cnn", "CNNDescriptor"),
}

TECHNIQUE_NAMES: tuple[str, ...] = tuple(_REGISTRY)

#: What a map is trained with unless told otherwise: the thesis's ensemble and the two cheap
#: baselines A-MuSIC chooses among (CoHOG costs ~0.5 s per frame at N = 1000: opt-in).
DEFAULT_TECHNIQUES: tuple[str, ...] = ("region_drosonet", "hog", "sad")


def technique_class(name: str) -> type[Technique]:
    """The class registered under ``name``; KeyError if there is none."""
    module_name, class_name = _REGISTRY[name]
    return getattr(importlib.import_module(module_name), class_name)


def make_technique(name: str, **params) -> Technique:
    """A new, unfitted technique; ValueError naming the known techniques for an unknown name."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown technique '{name}' (known: {', '.join(TECHNIQUE_NAMES)})")
    return technique_class(name)(**params)


def trainable_names() -> tuple[str, ...]:
    """Techniques a map upload alone can train (not those needing a user file), defaults first."""
    rest = [n for n in TECHNIQUE_NAMES if n not in DEFAULT_TECHNIQUES and not technique_class(n).needs_user_file]
    return DEFAULT_TECHNIQUES + tuple(rest)


def check_trainable(names, params=None, user_files: bool = False) -> dict[str, dict]:
    """Validate a training request without building anything: known, distinct techniques that a
    map upload can train (with ``user_files``, also those needing a file the caller supplies) and
    each one's parameters (:meth:`Technique.check_params`); returns the given parameters per
    technique. ValueError saying what is wrong."""
    names = list(names)
    if not names:
        raise ValueError("no technique to train")
    if len(set(names)) != len(names):
        raise ValueError(f"techniques listed twice: {names}")
    known = TECHNIQUE_NAMES if user_files else trainable_names()
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"unknown technique(s) {', '.join(unknown)} (known: {', '.join(known)})")
    params = dict(params or {})
    stray = [n for n in params if n not in names]
    if stray:
        raise ValueError(f"parameters given for technique(s) not being trained: {', '.join(stray)}")
    for name, p in params.items():
        if not isinstance(p, dict):
            raise ValueError(f"{name}: parameters must be a mapping, got {type(p).__name__}")
        technique_class(name).check_params(p)
    return {n: dict(params.get(n) or {}) for n in names}


__all__ = ["DEFAULT_TECHNIQUES", "NotFittedError", "Param", "TECHNIQUE_NAMES", "Technique", "check_trainable",
           "make_technique", "technique_class", "trainable_names"]
