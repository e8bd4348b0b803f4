"""`make_segmenter(profile)`: the segmentation backend a perception profile names.

Its own module because the SAM backends (`sam.py`) build on the classical one (`segment.py`,
their seed masks): the factory sits above both, so neither imports the other back.
"""

from __future__ import annotations

from dlo_data.perception.profile import PerceptionProfile
from dlo_data.perception.segment import ClassicalSegmenter, Segmenter


def make_segmenter(profile: PerceptionProfile) -> Segmenter:
    """The backend the profile names; SAM adapters import torch/transformers only here."""
    backend = profile.segmentation.backend
    if backend == "classical":
        return ClassicalSegmenter(profile)
    from dlo_data.perception import sam

    return sam.make_sam_segmenter(profile)
