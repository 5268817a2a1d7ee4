"""Registry of the VPR techniques, by the names the CLI and the API use.

Each entry maps a method name to the module and class implementing :class:`~.base.Technique`.
Modules are imported on first use so that, e.g., ONNX Runtime is only loaded when a CNN is used.
"""
from __future__ import annotations

import importlib

from .base import NotFittedError, Technique

_REGISTRY: dict[str, tuple[str, str]] = {
    "drosonet": ("service.vpr.techniques.droso", "DrosoNet"),
    "voting": ("service.vpr.techniques.droso", "Voting"),
    "region_drosonet": ("service.vpr.techniques.droso", "RegionDrosoNet"),
    "flynet": ("service.vpr.techniques.droso", "FlyNet"),
    "hog": ("service.vpr.techniques.hog", "HOG"),
    "cohog": ("service.vpr.techniques.cohog", "CoHOG"),
    "sad": ("service.vpr.techniques.sad", "SAD"),
    "cnn": ("service.vpr.techniques.cnn", "CNNDescriptor"),
}

TECHNIQUE_NAMES: tuple[str, ...] = tuple(_REGISTRY)


def technique_class(name: str) -> type[Technique]:
    """The class registered under ``name``; KeyError if there is none."""
    module_name, class_name = _REGISTRY[name]
    return getattr(importlib.import_module(module_name), class_name)


def make_technique(name: str, **params) -> Technique:
    """A new, unfitted technique; ValueError naming the known techniques for an unknown name."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown technique '{name}' (known: {', '.join(TECHNIQUE_NAMES)})")
    return technique_class(name)(**params)


__all__ = ["Technique", "NotFittedError", "TECHNIQUE_NAMES", "technique_class", "make_technique"]
