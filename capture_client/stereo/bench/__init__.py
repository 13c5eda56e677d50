"""``relief bench stereo``: speed against error of the filter-bank matcher and OpenCV, fairly.

Rows (DESIGN.md "Bench JSON", stereo): ``filterbank`` (the default preset, raw),
``filterbank+post`` (plus the product's post-processing, DisparityPostprocessor with the
client's defaults), ``cv2_bm``, ``cv2_sgbm_3way`` and ``cv2_sgbm_3way+post`` (SGBM's output
through exactly the same post-processing); ``--presets all`` adds the other presets; where
a preset may match at reduced resolution (``fine_level`` > 0) SGBM also runs at that
resolution (``cv2_sgbm_3way_half`` / ``_quarter``). Datasets of the chosen split
(``--split``, default ``eval``: what tuning never saw): ``walk720_<look>`` and
``walk256_<look>`` (the synthetic walker, every pair of the scene in turn), ``realtex_<photo>``
(layered photographs, common.synthetic.realtex: 720x576, full range, no mask) and
``hard_<case>`` (every hard case).

How it stays honest (DESIGN.md "How we measure"): every method gets the same frames, the
same range and the same mask for post-processing. OpenCV gets ``minDisparity = dmin`` and
the range rounded up to 16; both images are padded on the left beforehand so that the
rounding does not cost it columns. Every method is scored on the same pixels: valid truth
minus the band no method can match (left pixels whose partner x - d leaves the right image
for some d of the range); a missing estimate counts as bad. Inputs are converted before the
clock starts and only the call is timed (warm-up, then the median of several runs; post-
processing timed apart and added). Our matcher gets the silhouette as its ROI on the walker
("model only what the scene needs"), OpenCV the whole frame, as each is used.
"""

from capture_client.stereo.bench.cli import (  # noqa: F401
    _Dataset,
    _presets,
    build_datasets,
    main,
)
from capture_client.stereo.bench.datasets import (  # noqa: F401
    F32,
    FALLBACK_WALK_SEEDS,
    GROUPS,
    SCENE_DEFAULT,
    SPLITS,
    BoolArray,
    Frame,
    _sample_frame,
    _scene_path,
    look_frames,
    looks_module,
    realtex_frames,
    walk_split,
    walking_frames,
)
from capture_client.stereo.bench.methods import (  # noqa: F401
    Method,
    Prepared,
    _bgr_u8,
    _bm_block,
    _grey_u8,
    _u8,
    cv2_left_pad,
    cv2_method,
    cv2_range,
    filterbank_method,
    make_methods,
    opencv_fits,
    product_postprocessor,
    reduced_level,
)
from capture_client.stereo.bench.report import (  # noqa: F401
    _add_ratios,
    _aggregate,
    _Row,
    _same,
    group_of,
    plot,
    run_dataset,
    summarise,
    targets,
)
from capture_client.stereo.bench.scoring import (  # noqa: F401
    Score,
    scored_pixels,
    unmatchable_band,
)
