"""MuSIC: Multi-technique SIC (thesis ch. 5.1.2, Fig. 5.3).

Every frame, SIC (``sic.py``, Eq. 5.1-5.3) runs on every technique's own z-scored vectors; one
technique is chosen, and its SIC match m is the match.

Choice rules (``rule=``):

- ``"theta"`` -- the thesis: the technique with the largest z-scored theta_m.
- ``"standing"`` -- theta_m's standing among the technique's own K candidates,
  (theta_m - mean(theta)) / std(theta).
- ``"margin"`` -- theta_m minus the best theta of a candidate more than 2W+2 places from m.
- ``"zmargin"`` (ours) -- that margin divided by the std of theta over the K candidates: the margin
  in the technique's own units, scale-free like ``standing`` but blind to the place's neighbours.

Why the other rules exist: theta sums z-scores, and a technique whose z-scored vectors are
heavier-tailed gets larger theta whatever its accuracy (``docs/design.md``, "SIC and MuSIC"). On
unclipped vectors (validation block, places 1000..1999, HOG + SAD, F = 20) the thesis rule picks SAD
on all 1000 frames (R@1 0.842, below HOG+SIC's 0.927; zmargin 0.941). The default clip (``clip=floor``,
``sic.py``) takes those tails away, and on the tuning block the thesis's rule is the best again
(``DEFAULT_RULE``, ``sic.py``: ``results/tuning/rule.json``).

Gap-filling decisions:

- Scores are compared per history frame: ``theta`` and ``margin`` are divided by the number of
  history frames that contributed (``n_frames``). When all techniques ran on all recent frames (plain
  MuSIC) this changes nothing; when some did not (A-MuSIC re-selection after a technique was
  inactive, or a technique that failed), it stops a technique with a fresh history from losing only
  because its sum has fewer terms.
- A technique whose current vector is constant is chosen only if no other technique has information;
  a failed technique (None, an exception, wrong shape, all NaN) is skipped and listed in ``failed``.
  If every technique fails the result has ``confidence = -inf``, ``technique = ""`` and, as the match,
  the previous match moved one place forward (the sequential assumption), or 0 on the first frame.
- ``confidence="theta"`` reports the chosen technique's raw theta_m (thesis, Eq. 5.2);
  ``confidence="score"`` reports the choice score instead (the default, see ``DEFAULT_CONFIDENCE``).
- Ties between techniques go to the one listed first.

Reliability flag (thesis ch. 6.2.3, future work: an online signal of whether a match is right).
``FrameResult.reliable`` is True when the rule ``reliable_rule`` holds:

- ``"agree"``: the match is within ``reliable_tol`` places of the previous frame's match moved one
  place forward (the sequence-predicted place), for the last ``reliable_frames`` frames in a row;
- ``"standing"`` / ``"margin"``: the chosen technique's standing / per-frame margin is at least
  ``reliable_threshold``;
- ``"agree+standing"``: both ``"agree"`` and ``"standing"``;
- ``"none"``: never reliable.

The defaults (``DEFAULT_RELIABILITY``) and their measured precision are recorded below.
"""
from __future__ import annotations

from .base import N_RANKED
from .sic import (CONFIDENCES, DEFAULT_RELIABILITY, DEFAULT_RULE,
                  RELIABILITY_RULES, RULES, THESIS, Evaluation, SICCore)

#: Parameter sets of ``;preset=``. ``thesis`` is the thesis exactly (ch. 5.2.3, ``sic.THESIS``).
#: There is one default: the constructor's (``sic.DEFAULT_*``), chosen on the tuning block.
#: ``tuned`` is a deprecated alias of that default (no keys of its own): a stored method string
#: that names it (a session checkpoint, a script) parses and means the default.
PRESETS = {"thesis": dict(THESIS), "tuned": {}}




class MuSIC(SICCore):
    """Online MuSIC over ``techniques`` (names) for a map of ``n_places`` places.

    Keywords: ``k``, ``f``, ``w`` (SIC), ``rule`` (see the module doc), ``confidence``, ``refine``,
    ``directions`` (``sic.py``), and the reliability options ``reliable_rule``,
    ``reliable_threshold``, ``reliable_tol``, ``reliable_frames``.
    """

    kind = "music"


__all__ = ["MuSIC", "Evaluation", "RULES", "CONFIDENCES", "RELIABILITY_RULES", "DEFAULT_RULE",
           "DEFAULT_RELIABILITY", "N_RANKED"]
