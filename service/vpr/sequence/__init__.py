"""The sequence layer (thesis ch. 5): online methods that turn per-frame similarity vectors into matches.

Every method takes one frame at a time (``wanted()`` / ``step()``, see ``base.py``) and batch
evaluation replays frames through the same object (``replay.py``). Methods: single frame, SIC
(``sic.py``), MuSIC (``music.py``), A-MuSIC (``a_music.py``), SeqSLAM (``seqslam.py``) and MPF
(``mpf.py``); ``spec.py`` parses the method strings of the CLI.
"""
from .a_music import AMuSIC
from .base import FrameResult, SingleFrame
from .mpf import MPF
from .music import MuSIC
from .replay import ReplayResult, from_matrices, replay
from .seqslam import SeqSLAM
from .sic import SIC, SICBank
from .spec import MethodSpec, build, parse

__all__ = ["AMuSIC", "FrameResult", "MPF", "MethodSpec", "MuSIC", "ReplayResult", "SIC", "SICBank",
           "SeqSLAM", "SingleFrame", "build", "from_matrices", "parse", "replay"]
