"""The security suite: every hole of issue 11 tried against a real server (sessions, bounds, revocation, crashes)."""
from __future__ import annotations

from pathlib import Path

from service.vpr.datasets import synthetic_route
from tests.support.server import encode_all


def quick_map(data_dir: Path, name: str = "route", places: int = 30, seed: int = 0):
    """A map trained with the two untrained techniques (hog, sad: seconds); returns the query frames as JPEG."""
    from service.store import ModelsStore

    refs, queries = synthetic_route(places, seed=seed)
    store = ModelsStore(data_dir)
    info = store.create_version(name, [(f"p{i:04d}.png", b) for i, b in enumerate(encode_all(refs))])
    store.train_version(name, info.version, techniques=("hog", "sad"), seed=seed)
    return encode_all(queries, ".jpg")
