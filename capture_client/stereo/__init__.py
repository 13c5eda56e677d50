"""Filter-based stereo depth core (client chain stages 4-5): rectified pair -> disparity.

``match(left, right, min_disparity, max_disparity, mask=None, **options)`` is the one-shot
API; :class:`FilterBankMatcher` the reusable object for a stream of same-sized frames;
``PRESETS`` run from fastest to most accurate, ``DEFAULT_PRESET`` is what a user should get.
Post-processing (speck / hole / spike removal, silhouette-bounded smoothing, cropping) lives
in :mod:`capture_client.stereo.postprocess`, hole filling (which the matcher uses too) in
:mod:`capture_client.stereo.holes`; disparity -> relief height is the next stage,
:mod:`capture_client.relief`.
"""

from capture_client.stereo.filterbank import FilterBankConfig, SteerableFilterBank
from capture_client.stereo.matcher import (
    DEFAULT_PRESET,
    PRESETS,
    FilterBankMatcher,
    MatcherConfig,
    MatchResult,
    make_config,
    match,
)

__all__ = ["DEFAULT_PRESET", "PRESETS", "FilterBankConfig", "FilterBankMatcher",
           "MatchResult", "MatcherConfig", "SteerableFilterBank", "make_config", "match"]
