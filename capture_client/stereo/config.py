"""Options and presets of the stereo core: what ``match(**options)`` and the scene's
``stereo_preset`` can say.

Stage 5 of the client pipeline, its settings: :class:`MatcherConfig` holds every option of
:class:`capture_client.stereo.matcher.FilterBankMatcher` (each field is also a ``match()``
keyword, checked here with the field's name in the error), ``PRESETS`` names the tuned
combinations from fastest to most accurate, and :func:`make_config` builds a config from a
preset plus overrides. Presets were chosen on the tuning splits only (walker tuning looks and
seeds, realtex tuning photographs).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from capture_client.stereo.filterbank import FilterBankConfig
from capture_client.stereo.interlace import INTERLACE_MODES
from capture_client.stereo.refine import RefineParams
from common.errors import StereoInputError


@dataclass(frozen=True)
class MatcherConfig:
    """Options of :class:`FilterBankMatcher` (every field is also a ``match(**options)`` key).

    ``window_px``: side of the square cost-aggregation window (odd). ``subpixel``:
    ``"equiangular"`` (right for L1 costs), ``"parabola"`` or ``"none"``. ``lr_check``: keep a
    pixel only if the right view's winner points back to within ``lr_tolerance_px``.
    ``uniqueness``: minimum relative margin (second best - best) / second best, second best
    taken more than 1 px from the winner; 0 disables. ``min_texture``: local filter energy
    (grey levels^2) below which a pixel is declared textureless (NaN).
    ``masked_aggregation``: with a mask, only mask pixels enter a window's cost sum, so
    the textureless blue screen next to the silhouette cannot drag the object's edges
    (zeroing costs outside changes every candidate's sum by the same per-pixel factor, so
    no renormalisation is needed for the winner or the subpixel fit). ``threads``: worker
    threads splitting the rows (1 = run inline). ``coarse_to_fine``: ``"auto"`` (wide range
    over a large area, e.g. a general pair without silhouette), ``"on"`` or ``"off"``: match
    at half resolution first, then full-resolution tiles of ``tile_px`` (rows, cols) search
    only the disparities seen nearby at the coarse level.
    ``edge_window_px``: 0 (off) or an odd window smaller than ``window_px`` that re-decides
    the pixels within ``edge_band_px`` of a depth edge (3x3 disparity max - min above
    ``edge_jump_px``, a missing neighbour counts) or of the silhouette's inner edge, with
    its own left-right check (``edge_lr_tolerance_px``); direct (not coarse-to-fine) path
    only. Hard cases, bad-2 after post-processing at 256x256: textureless 2.31 -> 2.09 %,
    grey/black/white clothes 3.20 -> 2.59 %, thin limbs 1.24 -> 1.20 %; the walker at
    720x576: 0.866 -> 0.875 % at +10-25 % time, so the presets leave it off.

    ``aggregation``: ``"sgm"`` (the default preset) aggregates the filter-bank cost along 8
    paths (sgm.py) instead of over a window: ``sgm_p1`` / ``sgm_p2`` are the penalties per
    descriptor channel for a 1-px step and a larger jump (``sgm_reduced_p1`` at half
    resolution), ``sgm_p2_edge_grey`` lowers P2 across intensity steps, ``sgm_uniqueness``
    is the margin a winner needs to count as sure, ``sgm_min_texture`` the filter energy
    below which a pixel has no evidence of its own, ``fill`` fills the pixels that fail the
    left-right check (occlusions from the surface behind, mismatches from their neighbours)
    so the map is dense, ``sgm_max_cells`` (ROI pixels x disparities) switches to half
    resolution, ``sgm_reduced_edge_window_px`` the window with which the full-resolution
    images then choose the surface at each depth edge (edge_layers.py; 0 = off),
    ``sgm_reduced_band_px`` the radius of the band of disparities around the half-resolution
    estimate that is matched again semi-globally at full resolution before that
    (band_sgm.py; 0 = off), ``sgm_subpixel_window_px`` the window of the subpixel re-fit.
    ``interlace`` ("auto", "on", "off"): whether a frame matched at half resolution is
    interlaced (interlace.py: "auto" looks for the comb of two fields); an interlaced one is
    matched there with ``sgm_interlaced_p1`` / ``sgm_interlaced_p2`` instead of
    ``sgm_reduced_p1`` / ``sgm_p2``.
    ``refine_iters`` (with ``refine_sigma_px``, ``refine_robust_grey``,
    ``refine_texture_grey``): passes of the per-pixel refinement by warping inside a mask
    (refine.py; 0 = off, whole frames never). ``align_rows``: measure the right image's
    vertical offset from each match and move it back before matching (alignment.py; a
    misaligned rig's first frame is matched two or three times). The window-only options
    above (``window_px``, coarse-to-fine, edge band, ``uniqueness``, ``min_texture``) belong
    to ``aggregation="window"``.
    """

    filters: FilterBankConfig = field(default_factory=FilterBankConfig)
    #: the bank for a match inside a silhouette (SGM only; None = ``filters``)
    mask_filters: FilterBankConfig | None = None
    window_px: int = 7
    subpixel: str = "equiangular"
    lr_check: bool = True
    lr_tolerance_px: int = 1
    uniqueness: float = 0.0
    min_texture: float = 1.0
    masked_aggregation: bool = True
    coarse_to_fine: str = "off"
    coarse_levels: int = 2
    coarse_window_px: int = 5
    refine_radius_px: int = 2
    fine_level: int = 0
    threads: int = 2
    edge_window_px: int = 0
    edge_jump_px: float = 1.5
    edge_band_px: int = 2
    edge_lr_tolerance_px: int = 1
    aggregation: str = "window"
    sgm_p1: float = 10.0
    sgm_reduced_p1: float = 25.0
    interlace: str = "auto"
    sgm_interlaced_p1: float = 10.0
    sgm_interlaced_p2: float = 30.0
    sgm_min_texture: float = 0.05
    sgm_p2: float = 120.0
    sgm_p2_edge_grey: float = 10.0
    sgm_uniqueness: float = 0.01
    fill: bool = True
    sgm_max_cells: int = 6_000_000
    sgm_subpixel_window_px: int = 5
    sgm_reduced_edge_window_px: int = 7
    sgm_reduced_band_px: int = 0
    refine_iters: int = 0
    refine_sigma_px: float = 1.5
    refine_robust_grey: float = 8.0
    refine_texture_grey: float = 2.0
    align_rows: bool = True

    def __post_init__(self) -> None:
        if self.window_px < 1 or self.window_px % 2 == 0:
            raise StereoInputError(f"MatcherConfig.window_px must be odd and >= 1, got "
                                   f"{self.window_px}", field="window_px",
                                   hint="give an odd window such as 5, 7 or 9")
        if self.subpixel not in ("equiangular", "parabola", "none"):
            raise StereoInputError(f"MatcherConfig.subpixel must be 'equiangular', 'parabola' "
                                   f"or 'none', got {self.subpixel!r}", field="subpixel")
        if self.coarse_to_fine not in ("auto", "on", "off"):
            raise StereoInputError(f"MatcherConfig.coarse_to_fine must be 'auto', 'on' or "
                                   f"'off', got {self.coarse_to_fine!r}", field="coarse_to_fine")
        if self.coarse_levels < 1 or self.refine_radius_px < 1:
            raise StereoInputError(f"MatcherConfig.coarse_levels and refine_radius_px must be "
                                   f">= 1, got {self.coarse_levels}, {self.refine_radius_px}",
                                   field="coarse_levels" if self.coarse_levels < 1
                                   else "refine_radius_px")
        if self.coarse_window_px < 1 or self.coarse_window_px % 2 == 0:
            raise StereoInputError(f"MatcherConfig.coarse_window_px must be odd and >= 1, got "
                                   f"{self.coarse_window_px}", field="coarse_window_px",
                                   hint="give an odd window such as 3 or 5")
        if not 0 <= self.fine_level <= 2:
            raise StereoInputError(f"MatcherConfig.fine_level must be 0, 1 or 2, got "
                                   f"{self.fine_level}", field="fine_level")
        if self.edge_window_px < 0 or (self.edge_window_px and (
                self.edge_window_px % 2 == 0 or self.edge_window_px >= self.window_px)):
            raise StereoInputError(f"MatcherConfig.edge_window_px must be 0 (off) or odd and "
                                   f"smaller than window_px {self.window_px}, got "
                                   f"{self.edge_window_px}", field="edge_window_px")
        if self.threads < 1:
            raise StereoInputError(f"MatcherConfig.threads must be >= 1, got {self.threads}",
                                   field="threads", hint="give 1 or the number of free cores")
        if self.aggregation not in ("window", "sgm"):
            raise StereoInputError(f"MatcherConfig.aggregation must be 'window' or 'sgm', got "
                                   f"{self.aggregation!r}", field="aggregation")
        if not (0 < self.sgm_p1 <= self.sgm_p2):
            raise StereoInputError(f"MatcherConfig needs 0 < sgm_p1 <= sgm_p2, got "
                                   f"{self.sgm_p1}, {self.sgm_p2}", field="sgm_p1",
                                   hint="give a positive sgm_p1 no larger than sgm_p2")
        if self.sgm_p2_edge_grey < 0 or not 0.0 <= self.sgm_uniqueness < 1.0:
            raise StereoInputError(f"MatcherConfig.sgm_p2_edge_grey must be >= 0 and "
                                   f"sgm_uniqueness in [0, 1), got {self.sgm_p2_edge_grey}, "
                                   f"{self.sgm_uniqueness}",
                                   field="sgm_p2_edge_grey" if self.sgm_p2_edge_grey < 0
                                   else "sgm_uniqueness")
        w = self.sgm_reduced_edge_window_px
        if w != 0 and (w < 3 or w % 2 == 0):
            raise StereoInputError(f"MatcherConfig.sgm_reduced_edge_window_px must be 0 (off) "
                                   f"or odd and >= 3, got {w}",
                                   field="sgm_reduced_edge_window_px",
                                   hint="give 7 (the default) or 0 to turn the step off")
        if self.interlace not in INTERLACE_MODES:
            raise StereoInputError(f"MatcherConfig.interlace must be one of "
                                   f"{', '.join(INTERLACE_MODES)}, got {self.interlace!r}",
                                   field="interlace",
                                   hint="give 'auto' to decide from each frame")
        if not (0 < self.sgm_interlaced_p1 <= self.sgm_interlaced_p2):
            raise StereoInputError(f"MatcherConfig needs 0 < sgm_interlaced_p1 <= "
                                   f"sgm_interlaced_p2, got {self.sgm_interlaced_p1}, "
                                   f"{self.sgm_interlaced_p2}", field="sgm_interlaced_p1")
        if not 0 <= self.sgm_reduced_band_px <= 16:
            raise StereoInputError(f"MatcherConfig.sgm_reduced_band_px must be 0 (off) to 16, "
                                   f"got {self.sgm_reduced_band_px}",
                                   field="sgm_reduced_band_px",
                                   hint="give a few px (the band's radius) or 0")
        self.refine_params()  # checks the refine_* fields
        if not 0.0 <= self.uniqueness < 1.0:
            raise StereoInputError(f"MatcherConfig.uniqueness must be in [0, 1), got "
                                   f"{self.uniqueness}", field="uniqueness")

    def refine_params(self) -> RefineParams:
        return RefineParams(self.refine_iters, self.refine_sigma_px, self.refine_robust_grey,
                            self.refine_texture_grey)


#: the five-channel bank (first and second derivatives) of a match inside a silhouette
_FIVE_CHANNELS = FilterBankConfig(sigmas_px=(1.5,), orders=(1, 2),
                                  orientations_deg=((0.0, 90.0), (0.0, 60.0, 120.0)))
_BALANCED = MatcherConfig(
    filters=FilterBankConfig(sigmas_px=(1.5,)), aggregation="sgm", refine_iters=3,
    mask_filters=_FIVE_CHANNELS)

#: ROI pixels x disparities above which even ``precise`` matches at half resolution
PRECISE_MAX_CELLS = 100_000_000

#: presets from fastest to most accurate; DEFAULT_PRESET is what a user gets without options
PRESETS: dict[str, MatcherConfig] = {
    "fast": MatcherConfig(filters=FilterBankConfig(
        orders=(1, 2), orientations_deg=((0.0, 90.0), (0.0, 60.0, 120.0))),
        window_px=5, uniqueness=0.0, coarse_to_fine="auto", fine_level=1),
    # dense by default: semi-global aggregation of the filter-bank cost (sgm.py), with the
    # sigma 1.5 (9x9 taps) bank; half resolution above sgm_max_cells (a full frame with a
    # wide range), full resolution inside a silhouette's box. Inside a silhouette the bank
    # drops the third-order filters (5 channels): on the walker's tuning looks at 720x576
    # bad-2 after post-processing 6.6 vs 7.2 % and ~30 % less stereo CPU; on a full frame
    # (the realtex tuning pairs) nine channels do better, 2.35 vs 2.69 %. Three passes of
    # the refinement by warping (refine.py; tuning looks: bad-2 after post 6.59 -> 6.37 %,
    # mean error within 8 px of the silhouette 0.72 -> 0.66 px)
    "balanced": _BALANCED,
    # balanced at full resolution on whole frames too, for offline work (``relief depth``'s
    # default), with the five-channel bank there as well and without the subpixel re-fit on
    # the raw cost (each cheaper, and on the tuning split no worse: realtex and the
    # walker's whole frames, see the bench records). Above PRECISE_MAX_CELLS (~600 MB of
    # cost and path volumes) it still halves the resolution rather than run out of memory.
    "precise": dataclasses.replace(_BALANCED, sgm_max_cells=PRECISE_MAX_CELLS,
                                   filters=_FIVE_CHANNELS, sgm_subpixel_window_px=0),
    # the window matcher of the earlier releases (sparse: NaN where the window cannot decide)
    "window": MatcherConfig(filters=FilterBankConfig(sigmas_px=(1.5,)), window_px=5,
                            coarse_to_fine="auto", fine_level=1),
    "thesis": MatcherConfig(),
    "accurate": MatcherConfig(filters=FilterBankConfig(sigmas_px=(2.0, 1.0)), window_px=9,
                              uniqueness=0.02, coarse_to_fine="auto"),
}
DEFAULT_PRESET = "balanced"
#: scene TOMLs say ``stereo_preset = "default"``
PRESET_ALIASES = {"default": DEFAULT_PRESET}

_FILTER_KEYS = {f.name for f in dataclasses.fields(FilterBankConfig)}
_MATCHER_KEYS = {f.name for f in dataclasses.fields(MatcherConfig)} - {"filters", "mask_filters"}


def make_config(preset: str = DEFAULT_PRESET, **options: Any) -> MatcherConfig:
    """A :class:`MatcherConfig` from a preset name plus overrides of matcher or filter fields.

    Unknown names are rejected by name (``ValueError``), e.g. ``Invalid option 'windw_px'``.
    """
    preset = PRESET_ALIASES.get(preset, preset)
    if preset not in PRESETS:
        raise StereoInputError(f"unknown stereo preset {preset!r}; choose one of "
                               f"{', '.join(PRESETS)}", field="preset")
    base = PRESETS[preset]
    filt = {k: v for k, v in options.items() if k in _FILTER_KEYS}
    mat = {k: v for k, v in options.items() if k in _MATCHER_KEYS}
    unknown = sorted(set(options) - set(filt) - set(mat))
    if unknown:
        raise StereoInputError(f"Invalid stereo option {unknown[0]!r}; valid options: "
                               f"{', '.join(sorted(_MATCHER_KEYS | _FILTER_KEYS))}",
                               field=unknown[0])
    filters = dataclasses.replace(base.filters, **filt) if filt else base.filters
    # a filter option applies to both banks (a preset may keep a smaller one for silhouettes)
    mask_filters = base.mask_filters
    if filt and mask_filters is not None:
        mask_filters = dataclasses.replace(mask_filters, **filt)
    return dataclasses.replace(base, filters=filters, mask_filters=mask_filters, **mat)
