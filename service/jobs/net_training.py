"""Training a DrosoNet-family technique's nets somewhere else: the seam the Ray executor uses.

A DrosoNet-family technique (drosonet, voting, region_drosonet, flynet) holds a
:class:`~service.vpr.drosonet.DrosoEnsemble` whose ``fit`` is ``set_weights(train_weights(x, ...))``,
and each net's trained weights depend only on the seed, the net's index and ``x``
(:meth:`DrosoEnsemble.train_weights`). :func:`fit_with` turns a *net trainer* — any function that
returns the float weights of all nets for ``x``, however it splits the work — into a
:data:`~service.store.models_store.FitFunction` for :meth:`ModelsStore.train_version`:

* the technique is fitted by its own ``fit`` (image checks, inputs, the place count: nothing is
  re-implemented here); only the ensemble's ``train_weights`` call is routed to the trainer, for
  the duration of that one fit;
* the ensemble then quantises the merged weights (``set_weights``) exactly as a local fit does;
  with ``centering``, the trainer also returns the per-slot input means it computed, restored
  through the ensemble's public ``load_arrays``;
* techniques without an ensemble (hog, sad, cohog, ...) are fitted here, unchanged.

Neither the techniques nor the store know about this; the trainer knows nothing of either.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from ..store.models_store import FitFunction
from ..vpr.drosonet import DEFAULT_SCHEDULE, DrosoEnsemble, TrainSchedule
from ..vpr.techniques import Technique

#: ``progress(fraction, message)``, the ensemble's convention; an exception it raises stops training.
NetProgress = Callable[[float, str], None]


@dataclass(frozen=True)
class TrainedNets:
    """What a net trainer returns: float32 ``weights`` (T, h, N) of every net, in net order, and
    the input means ``mu`` (P, 2048) float16 it computed when the ensemble centres its inputs."""

    weights: np.ndarray
    mu: np.ndarray | None = None


#: ``train_nets(ensemble, x, schedule, progress) -> TrainedNets``: train every net of ``ensemble``
#: on inputs ``x`` (N, P, 2048) uint8; must not modify ``ensemble``.
NetTrainer = Callable[[DrosoEnsemble, np.ndarray, TrainSchedule, NetProgress | None], TrainedNets]


def ensemble_of(technique: Technique) -> DrosoEnsemble | None:
    """The technique's DrosoNet ensemble, or None when it has none (it is then fitted locally)."""
    ensemble = getattr(technique, "ensemble", None)
    return ensemble if isinstance(ensemble, DrosoEnsemble) else None


def fit_with(train_nets: NetTrainer) -> FitFunction:
    """A fit function that trains ensembles' nets with ``train_nets`` and fits everything else here."""

    def fit(technique: Technique, references: Sequence[np.ndarray], progress: NetProgress) -> None:
        ensemble = ensemble_of(technique)
        if ensemble is None:
            technique.fit(references, progress=progress)
            return
        trained: list[TrainedNets] = []

        def train_weights(x: np.ndarray, schedule: TrainSchedule | None = None, nets=None,
                          progress: NetProgress | None = None, chunk: int = 1024) -> np.ndarray:
            if nets is not None:
                raise RuntimeError("a routed ensemble training trains all nets")
            result = train_nets(ensemble, x, schedule or DEFAULT_SCHEDULE, progress)
            expected = (ensemble.n_nets, ensemble.hidden, x.shape[0])
            if result.weights.shape != expected:
                raise RuntimeError(f"the net trainer returned weights {result.weights.shape}, expected {expected}")
            trained.append(result)
            return result.weights

        ensemble.train_weights = train_weights  # this instance, this fit only
        try:
            technique.fit(references, progress=progress)
        finally:
            del ensemble.train_weights
        if len(trained) != 1:
            raise RuntimeError(
                f"{technique.name}: its fit trained {len(trained)} times through the ensemble, expected once")
        if ensemble.centering:
            if trained[0].mu is None:
                raise RuntimeError("the net trainer returned no input means for a centring ensemble")
            ensemble.load_arrays({**ensemble.arrays(), "mu": trained[0].mu}, technique.n_places)

    return fit
