"""A-MuSIC: Adaptive MuSIC (thesis ch. 5.1.3, Eq. 5.4, 5.5, 5.6, Fig. 5.4, Table 5.2).

A-MuSIC runs MuSIC (``music.py``) on a subset of the techniques and changes the subset only when the
sequential consistency of the running ones degrades:

- **Selection** (Eq. 5.4, 5.5): over a window of selection frames every technique runs and MuSIC's
  choice per frame is recorded (``th``); ``rho_t`` = |th^t| / M is the share of frames on which t was
  chosen. Techniques join the active subset by decreasing rho until the cumulative rho reaches E.
- **Steady state**: only the active techniques run; MuSIC chooses among them.
- **Trigger** (Eq. 5.6): per active technique and frame the error epsilon is stored; ``ch`` holds the
  errors of the last F steady frames, ``ch'`` those of the next F' = F frames. A paired, one-tailed
  t-test (H1: mean(ch') > mean(ch), ``scipy.stats.ttest_rel(ch', ch, alternative="greater")``) at
  level P decides; on rejection a re-selection with all techniques runs over the next F frames.
  ``ch`` is replaced by ``ch'`` whatever the outcome.
- The first selection happens at the start of the sequence, with all techniques.
- Defaults (Table 5.2, "best ratio"): K = 200, F = 25, E = 0.7, W = 3, P = 0.01.

Gap-filling decisions (the thesis leaves these open; ``docs/design.md``, "A-MuSIC", fixes the first two):

1. The error is ``epsilon_t = -theta_m^t / (F + 1)`` (lower consistency = higher error), theta_m^t
   being technique t's own SIC maximum on that frame (not only the chosen technique's).
2. A re-selection runs *all* techniques over the *next* F frames. (The thesis text also says the
   re-selection uses "the same F' frames that triggered" it, but during those frames only the active
   techniques ran, so they alone could never bring an inactive technique back; Fig. 5.7 shows
   re-selection stages with all techniques running, which is what we do.)
3. The selection window is F frames in the thesis preset (``select_frames``; the default is shorter,
   see ``DEFAULT_SELECT_FRAMES``; ``ch`` then starts empty and the first test is 2F frames after
   the selection), and M in Eq. 5.5 is the number of those frames on which some
   technique produced a match (Eq. 5.4 lists F+1 entries; the window actually counted has F).
4. Pairing: ``ch`` and ``ch'`` are (F x |active|) arrays, element (frame offset, technique) paired
   with the same element of the other; pairs where either value is missing (a failed technique) are
   dropped. Right after a selection ``ch`` is initialised with the new active techniques' errors over
   the selection window (all techniques ran there), so the first test happens F steady frames later.
   A t-test that cannot be computed (fewer than 2 pairs, zero variance of the differences) does not
   trigger.
5. Ties in rho go to the cheaper technique (when costs are known), then to the one listed first. A
   technique with rho = 0 is never added (it cannot help reach E).
6. Failures: a failed active technique is skipped for that frame (MuSIC chooses among the others);
   if *every* active technique fails on a frame, a re-selection with all techniques starts on the
   next frame. Failed frames during a selection do not count in M.

7. ``error="theta"`` is decision 1's ``-theta_m / (F+1)`` (the thesis preset). It is a moving sum
   over F+1 frames, so consecutive errors are strongly autocorrelated, which the t-test assumes they
   are not: on steady routes it fires spuriously (synthetic steady route: 3 re-selections in 300
   frames at P = 0.01; Nordland tuning block, ``amusic.json``, E = 0.7 with F-frame selections: 4
   re-selections at P = 0.01 and 0.05, against 1 and 2 with ``current``, at 57 % of MuSIC's runs
   against 44 % and 49 %, R@1 0.992 all). ``error="current"`` uses only the current frame's own
   term of theta_m (f = 0, the z-scored window maximum at m) -- the same quantity without the
   overlap -- and is the tuning block's choice (``amusic.json``).

Beyond the thesis (ch. 5.4 and 6.2.2) -- a per-frame latency budget:

- The constructor takes per-technique costs in ms (``costs``; updatable online with
  :meth:`AMuSIC.update_cost`) and ``budget_ms``. The steady-state subset is built as above, by
  decreasing rho (ties: cheaper first), but a technique whose cost does not fit in what is left of
  the budget is skipped and the next one tried, until the cumulative rho reaches E or no technique
  is left; there is always at least one (if none fits, the cheapest). When a cost update makes the
  current subset exceed the budget, the subset is rebuilt from the last rho at once (and ``ch`` is
  restarted, since the pairing no longer holds).
- A technique whose cost alone exceeds the budget is left out of re-selections too (it could never
  be selected). A re-selection stage still runs every other technique, so its frames may exceed the
  budget: this is the price of the thesis's selection mechanism, and :meth:`planned_cost_ms` tells
  the caller what the next frame will cost.
- Measured on corridor with VPR-Bench's stored costs (HOG 13.5, CoHOG 134, CALC 54, NetVLAD 3070 ms;
  ``benchmarks/sequence_corridor.py``, tuned preset): no budget -> NetVLAD, R@1 1.000, 3115 ms per
  frame on average; 200 ms -> CoHOG, R@1 0.991, 156 ms; 60 ms -> HOG, R@1 0.928, 31 ms.

Reliability flag: as MuSIC's (``music.py``).
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np
from scipy import stats

from .base import FrameResult, check_state
from .music import DEFAULT_RELIABILITY, DEFAULT_RULE, MuSIC

ERRORS = ("theta", "current")
#: Table 5.2's "best ratio" configuration (K = 200, F = 25, E = 0.7, W = 3, P = 0.01) with the
#: thesis's choice rule and confidence (ch. 5.1.2, Eq. 5.2) and decision 1's error
#: (-theta_m / (F+1)): ``;preset=thesis``.
THESIS = {"k": 200, "f": 25, "w": 3, "e": 0.7, "p": 0.01, "rule": "theta", "confidence": "theta",
          "error": "theta", "select_frames": None, "clip": "none",
          "predict": False, "select_history": "full"}
#: The defaults, chosen on the Nordland tuning block (places 0..999, winter vs summer, tolerance 1;
#: RegionDrosoNet, HOG, SAD) by ``benchmarks/tuning/sequence.py amusic`` (``results/tuning/amusic.json``:
#: E in {0.5, 0.7, 0.9} x error x selection frames in {10, 20, F} x P in {0.01, 0.05} x selection
#: history, with MuSIC's K, F, W, rule, clip and prediction), rule fixed before the run: the largest
#: R@1 among settings that run at most half of MuSIC's technique evaluations, within 0.005 of it the
#: fewest runs, then Table 5.2's E and P. Winner: E = 0.9, error ``current``, 10 selection frames,
#: P = 0.01: R@1 0.992 (MuSIC 0.993) at 41% of MuSIC's runs, 2 re-selections. Beside it: E = 0.7,
#: ``current``, 20 frames 0.992 at 44%; 10 frames 0.980 at 35%; error ``theta`` re-selects more
#: (E = 0.5, F frames: 4 re-selections, 57% of the runs, against 1 and 44% with ``current``).
DEFAULT_K = 200
DEFAULT_F = 80
DEFAULT_W = 1
DEFAULT_E = 0.9
DEFAULT_P = 0.01
DEFAULT_ERROR = "current"
#: How many frames a selection stage runs every technique (the thesis: F, decision 3); chosen in the
#: same grid. Shorter selections cost less, so the t-test's re-selections are affordable.
DEFAULT_SELECT_FRAMES: int | None = 10
#: How a selection stage compares techniques (rho, Eq. 5.5): ``"full"`` (the thesis) counts MuSIC's
#: choice on each technique's whole history, so a technique that was inactive (at most the stage's
#: frames) competes against the incumbents' F + 1; ``"equal"`` counts the choice over the stage's own
#: frames only, which every technique ran (the match itself still uses the whole history). On the
#: tuning block the two gave identical results in all 36 pairs of the grid, so the tie goes to the
#: thesis's ``"full"``.
SELECT_HISTORIES = ("full", "equal")
DEFAULT_SELECT_HISTORY = "full"
#: ``thesis`` is the thesis exactly; ``tuned`` is a deprecated alias of the defaults (see
#: ``music.PRESETS``).
PRESETS = {"thesis": dict(THESIS), "tuned": {}}


class AMuSIC:
    """Online A-MuSIC over ``techniques`` (names) for a map of ``n_places`` places.

    The serving layer holds one per robot: ``wanted()`` names the techniques to run on the next frame,
    ``step(vectors)`` takes their vectors (``None`` or an exception instance = failed this frame;
    a name that is not one of the techniques is a ``ValueError``; a known technique that was not
    wanted is ignored) and returns a :class:`~service.vpr.sequence.base.FrameResult` whose
    ``active`` lists the techniques that ran on this frame, ``reselected`` says whether the frame
    belongs to a selection stage, and ``next_wanted`` repeats ``wanted()`` for the next frame.
    Keywords: ``k, f, w, e, p`` (Table 5.2), ``rule``, ``confidence``, ``refine``, ``directions``
    (``music.py``, ``sic.py``), ``error`` (see decision 7), ``costs`` / ``budget_ms``, and the
    reliability options of ``music.py``. The defaults are the tuning block's choice (above);
    ``PRESETS["thesis"]`` is Table 5.2.
    """

    kind = "a_music"
    # per-robot state, set by reset() and restore()
    _active: tuple[str, ...]
    _rho: dict[str, float] | None
    _ch: np.ndarray | None
    _chp: list[np.ndarray]

    def __init__(self, techniques: Sequence[str], n_places: int, k: int = DEFAULT_K,
                 f: int = DEFAULT_F, w: int = DEFAULT_W, e: float = DEFAULT_E, p: float = DEFAULT_P,
                 rule: str = DEFAULT_RULE, confidence: str | None = None, refine: bool = False,
                 directions: str = "forward", costs: Mapping[str, float] | None = None,
                 budget_ms: float | None = None, error: str = DEFAULT_ERROR,
                 select_frames: int | None = DEFAULT_SELECT_FRAMES, candidates: int | None = None,
                 clip: str | None = None, predict: bool | None = None, select_history: str = DEFAULT_SELECT_HISTORY,
                 void: Any = None, repeats: Any = None, hold: bool = False, **reliability: Any) -> None:
        rel = {**DEFAULT_RELIABILITY, **reliability}
        unknown = set(rel) - set(DEFAULT_RELIABILITY)
        if unknown:
            raise ValueError(f"unknown A-MuSIC option(s) {sorted(unknown)}")
        self._music = MuSIC(techniques, n_places, k=k, f=f, w=w, rule=rule, confidence=confidence,
                            refine=refine, directions=directions, candidates=candidates, clip=clip,
                            predict=predict, void=void, repeats=repeats, hold=hold, **rel)
        if int(f) < 1:
            raise ValueError("A-MuSIC needs F >= 1 (the selection window and the t-test use F frames)")
        if not 0.0 < float(e) <= 1.0:
            raise ValueError(f"E must be in (0, 1], got {e}")
        if not 0.0 < float(p) < 1.0:
            raise ValueError(f"P must be in (0, 1), got {p}")
        if error not in ERRORS:
            raise ValueError(f"unknown error {error!r}; choose one of {ERRORS}")
        if select_history not in SELECT_HISTORIES:
            raise ValueError(f"select_history must be one of {SELECT_HISTORIES}, got {select_history!r}")
        self.select_history = select_history
        if select_frames is not None and int(select_frames) < 1:
            raise ValueError(f"select_frames must be >= 1, got {select_frames}")
        self.error = error
        self.select_frames = int(f) if select_frames is None else int(select_frames)
        self.techniques = self._music.techniques
        self.n_places = self._music.n_places
        self.E = float(e)
        self.P = float(p)
        self.costs: dict[str, float] = {}
        for name, ms in (costs or {}).items():
            self._check_cost(name, ms)
            self.costs[name] = float(ms)
        if budget_ms is not None:
            budget_ms = float(budget_ms)
            if not budget_ms > 0:
                raise ValueError(f"budget_ms must be > 0, got {budget_ms}")
            missing = [t for t in self.techniques if t not in self.costs]
            if missing:
                raise ValueError(f"budget_ms needs a cost for every technique; missing {missing}")
        self.budget_ms = budget_ms
        self.reset()

    # -- configuration -----------------------------------------------------------------------
    @property
    def F(self) -> int:
        return self._music.F

    @property
    def candidates(self) -> int:
        """Places kept per frame and technique (0: whole vectors); see ``SICCore.candidates``."""
        return self._music.candidates

    @property
    def params(self) -> dict[str, Any]:
        out = {**self._music.params, "e": self.E, "p": self.P, "budget_ms": self.budget_ms,
               "error": self.error, "select_frames": self.select_frames}
        if self.select_history != "full":  # absent for the thesis's, so states saved before it still load
            out["select_history"] = self.select_history
        return out

    def _check_cost(self, name: str, ms: float) -> None:
        if name not in self.techniques:
            raise ValueError(f"cost for unknown technique {name!r}; techniques are {list(self.techniques)}")
        if not (isinstance(ms, (int, float)) and math.isfinite(ms) and ms >= 0):
            raise ValueError(f"cost of {name!r} must be a finite number of ms >= 0, got {ms!r}")

    def update_cost(self, name: str, ms: float) -> None:
        """Record a newly measured cost (ms) of one technique; re-fits the subset to the budget."""
        self._check_cost(name, ms)
        self.costs[name] = float(ms)
        if self.budget_ms is not None and self._phase == "steady" and self._rho is not None:
            new = self._select(self._rho)
            if new != self._active:
                self._active = new
                self._ch = None
                self._chp = []

    def planned_cost_ms(self) -> float:
        """Sum of the known costs of the techniques wanted on the next frame."""
        return float(sum(self.costs.get(t, 0.0) for t in self.wanted()))

    # -- state -------------------------------------------------------------------------------
    def reset(self) -> None:
        self._music.reset()
        self._start_selection()
        self._active = self._eligible()
        self._rho = None
        self._ch = None
        self._chp = []
        self._reselections = 0  # re-selections triggered by the t-test or by failures
        self._last_p = float("nan")

    def _start_selection(self) -> None:
        self._phase = "select"
        self._sel_n = 0           # frames with a match in this selection window (M)
        self._sel_seen = 0        # frames of the window so far that carry evidence
        self._sel_frames = 0      # frames of the window so far stored in SIC's history
        self._sel_counts = {t: 0 for t in self.techniques}
        self._sel_errors: list[np.ndarray] = []

    def _eligible(self) -> tuple[str, ...]:
        """Techniques a selection runs: all, minus those that alone exceed the budget."""
        if self.budget_ms is None:
            return self.techniques
        fits = tuple(t for t in self.techniques if self.costs[t] <= self.budget_ms)
        return fits or (min(self.techniques, key=lambda t: (self.costs[t], self.techniques.index(t))),)

    # -- online interface --------------------------------------------------------------------
    def wanted(self) -> list[str]:
        return list(self._eligible() if self._phase == "select" else self._active)

    def step(self, vectors: Mapping[str, Any], evidence: bool = True) -> FrameResult:
        """One frame; ``evidence=False`` (a blank frame, a robot standing still: ``evidence.py``): the
        frame is matched, but it does not count in a selection nor enter the t-test's windows, and it
        holds the reliability flag; a match on a void place is treated the same."""
        running = tuple(self.wanted())
        selecting = self._phase == "select"
        if selecting and self.select_history == "equal":
            # rho from equal histories: only this stage's frames, on which every technique ran
            chosen = self._music.evaluate(vectors, running, history=self._sel_frames + 1, evidence=evidence).technique
            ev = self._music.evaluate(vectors, running, again=True, evidence=evidence)
        else:
            ev = self._music.evaluate(vectors, running, evidence=evidence)
            chosen = ev.technique
        self._music.with_evidence(ev, evidence)
        reliable = self._music.judge(ev)
        F = self.F
        if self.error == "theta":  # epsilon (gap-filling 1)
            errors = {t: -th / (F + 1) for t, th in ev.theta_m.items()}
        else:
            errors = {t: -c for t, c in ev.current.items()}
        notes = list(ev.notes)
        if not ev.evidence:
            notes.append("no evidence on this frame: not counted by the selection or the t-test")
        if selecting:
            self._sel_frames += 0 if ev.held else 1  # frames of the stage in SIC's history
            if ev.evidence:  # the stage lasts until select_frames frames with evidence
                self._sel_seen += 1
                if chosen:
                    self._sel_counts[chosen] += 1
                    self._sel_n += 1
                self._sel_errors.append(np.array([errors.get(t, np.nan) for t in self.techniques]))
            if self._sel_seen >= self.select_frames:
                self._finish_selection()
                notes.append(f"selection done: rho={self._rho}, active={list(self._active)}")
        else:
            if not ev.technique:
                notes.append("every active technique failed: re-selection with all techniques")
                self._reselections += 1
                self._start_selection()
            elif ev.evidence:
                self._chp.append(np.array([errors.get(t, np.nan) for t in self._active]))
                if len(self._chp) >= F and self._trigger():  # _trigger also replaces ch by ch'
                    notes.append(f"t-test p={self._last_p:.3g} < P={self.P}: re-selection")
                    self._reselections += 1
                    self._start_selection()
        return FrameResult(ev.match, ev.confidence, ev.technique, running, selecting,
                           tuple(self.wanted()), reliable, ev.ranked, ev.failed, ev.frame, ev.scores,
                           tuple(notes))

    # -- selection and trigger ---------------------------------------------------------------
    def _select(self, rho: Mapping[str, float]) -> tuple[str, ...]:
        """Eq. 5.5 subset: by decreasing rho until the cumulative rho reaches E, within the budget."""
        cost = {t: self.costs.get(t, 0.0) for t in self.techniques}
        order = sorted(self.techniques, key=lambda t: (-rho[t], cost[t], self.techniques.index(t)))
        chosen: list[str] = []
        cum = spent = 0.0
        for t in order:
            if chosen and (cum >= self.E - 1e-12 or rho[t] <= 0.0):
                break
            if self.budget_ms is not None and spent + cost[t] > self.budget_ms:
                continue
            chosen.append(t)
            cum += rho[t]
            spent += cost[t]
        if not chosen:  # nothing fits the budget: the cheapest technique
            chosen = [min(self.techniques, key=lambda t: (cost[t], -rho[t], self.techniques.index(t)))]
        return tuple(t for t in self.techniques if t in chosen)

    def _finish_selection(self) -> None:
        m = max(self._sel_n, 1)
        self._rho = {t: self._sel_counts[t] / m for t in self.techniques}
        self._active = self._select(self._rho)
        idx = [self.techniques.index(t) for t in self._active]
        errs = np.stack(self._sel_errors)[:, idx]
        self._ch = errs[-self.F:] if len(errs) >= self.F else None
        self._chp = []
        self._phase = "steady"

    def _trigger(self) -> bool:
        """Paired one-tailed t-test of ch' against ch at level P (gap-filling 4)."""
        chp = np.stack(self._chp)
        ch = self._ch
        self._ch = chp
        self._chp = []
        self._last_p = float("nan")
        if ch is None or ch.shape != chp.shape:
            return False
        a, b = chp.reshape(-1), ch.reshape(-1)
        ok = np.isfinite(a) & np.isfinite(b)
        if ok.sum() < 2:
            return False
        d = a[ok] - b[ok]
        if not np.any(d != d[0]):
            return False  # zero variance: the test is undefined
        p = float(stats.ttest_rel(a[ok], b[ok], alternative="greater").pvalue)
        self._last_p = p
        return bool(np.isfinite(p) and p < self.P)

    # -- persistence -------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return self._state(self._music.state_dict())

    def state_view(self) -> dict[str, Any]:
        """:meth:`state_dict` without copying MuSIC's ring buffers (``SICCore.state_view``)."""
        return self._state(self._music.state_view())

    def _state(self, music: dict[str, Any]) -> dict[str, Any]:
        F = self.F
        return {
            "kind": self.kind, "techniques": list(self.techniques), "n_places": self.n_places,
            "params": self.params, "music": music, "costs": dict(self.costs),
            "phase": self._phase, "sel_n": self._sel_n, "sel_seen": self._sel_seen, "sel_frames": self._sel_frames,
            "sel_counts": dict(self._sel_counts),
            "sel_errors": (np.stack(self._sel_errors) if self._sel_errors
                           else np.zeros((0, len(self.techniques)))),
            "active": list(self._active), "rho": None if self._rho is None else dict(self._rho),
            "ch": self._ch, "chp": (np.stack(self._chp) if self._chp else np.zeros((0, len(self._active)))),
            "reselections": self._reselections, "last_p": self._last_p, "f": F,
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        check_state(state, self.kind, self.techniques, self.n_places)
        mine = {k: v for k, v in self.params.items() if k != "budget_ms"}
        theirs = {k: v for k, v in dict(state.get("params", {})).items() if k != "budget_ms"}
        if mine != theirs:
            raise ValueError(f"state dict params {theirs} != {mine}")
        self._music.load_state_dict(state["music"])
        for name, ms in dict(state.get("costs", {})).items():
            self._check_cost(name, ms)
        self.costs = {k: float(v) for k, v in dict(state.get("costs", {})).items()}
        self._phase = str(state["phase"])
        if self._phase not in ("select", "steady"):
            raise ValueError(f"bad phase {self._phase!r} in state dict")
        self._sel_n = int(state["sel_n"])
        self._sel_seen = int(state["sel_seen"])
        self._sel_frames = int(state.get("sel_frames", self._sel_seen))  # saved before frames without evidence
        self._sel_counts = {t: int(state["sel_counts"][t]) for t in self.techniques}
        self._sel_errors = [np.asarray(r, dtype=np.float64) for r in np.asarray(state["sel_errors"])]
        self._active = tuple(state["active"])
        self._rho = None if state["rho"] is None else {t: float(state["rho"][t]) for t in self.techniques}
        self._ch = None if state["ch"] is None else np.asarray(state["ch"], dtype=np.float64)
        self._chp = [np.asarray(r, dtype=np.float64) for r in np.asarray(state["chp"])]
        self._reselections = int(state["reselections"])
        self._last_p = float(state["last_p"])

    @property
    def reselections(self) -> int:
        """Re-selections triggered so far (the first selection at the sequence start not counted)."""
        return self._reselections

    @property
    def active(self) -> tuple[str, ...]:
        return self._active

    @property
    def phase(self) -> str:
        return self._phase
