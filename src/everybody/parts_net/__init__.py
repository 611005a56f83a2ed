"""The learned part segmenter (``model``: network, inference, checkpoints; ``train``: its training).

``everybody train-parts`` trains it on synthetic renders; ``--parts net`` (``everybody detect`` and
``everybody fit`` on photos) uses the shipped one, ``everybody/weights/parts.pt``.
"""

from pathlib import Path

__all__ = ["DEFAULT_WEIGHTS"]

DEFAULT_WEIGHTS = Path(__file__).resolve().parent.parent / "weights" / "parts.pt"  # the shipped segmenter
