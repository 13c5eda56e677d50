"""The figures the tests' accuracy and quality guards are set from, measured the way the
guards measure them, and the command that measures them again.

A guard sits at the figure measured on the code it was set with plus a margin: 15 % more
error (bad-2 %, squared error for a PSNR, 1 - SSIM for an SSIM), and for bad-2 figures on
a few hundred pixels an absolute floor of a few pixels' worth, since a figure of 0 would
otherwise allow nothing. The synthetic frames are seeded and the matcher and the renderer
give the same output on every run (the run-to-run spread is nil), so the margin is what a
change of compiler or CPU may move, not noise. ``GUARDS`` holds each measured figure
beside its margin; the tests import the limits from here, and

    .venv/bin/python tests/guard_figures.py [--check] [NAME_PREFIX ...]

measures every figure again and prints it beside the recorded one and the limit
(``--check``: exit 1 when a figure is past its limit or has moved off the recorded one by
more than 2 %, i.e. the record is stale). Where a figure improves, the record and with it
the guard follow in the same commit.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class Guard:
    """A recorded figure and how far a test lets it move. ``kind``: ``error`` (lower is
    better: bad-2 %), ``psnr_db`` or ``ssim`` (higher is better)."""

    measured: float
    kind: str = "error"
    margin: float = 0.15
    floor: float = 0.0

    @property
    def limit(self) -> float:
        if self.kind == "error":
            return self.measured * (1.0 + self.margin) + self.floor
        if self.kind == "psnr_db":   # 15 % more squared error
            return self.measured - 10.0 * math.log10(1.0 + self.margin)
        if self.kind == "ssim":
            return 1.0 - (1.0 - self.measured) * (1.0 + self.margin)
        raise ValueError(f"unknown guard kind {self.kind!r}")

    def holds(self, value: float) -> bool:
        return value <= self.limit if self.kind == "error" else value >= self.limit


#: a bad-2 floor of 0.5 points: 3 of the ~640 valid pixels of a 96x96 hard-case frame
_HARD_FLOOR = 0.5

GUARDS: dict[str, Guard] = {
    # two 720x576 walker frames (tests/capture_client/stereo/test_stereo_matcher.py), default
    # preset + post-processing, bad-2 %; SGBM_3WAY with the same post-processing: 6.77 %;
    # one of the two SGM path sweeps lost: 5.49 %
    "walker720_bad2_pct": Guard(4.93),
    # the hard cases at 96x96 (tests/capture_client/stereo/test_stereo_hardcases.py),
    # default preset + post-processing, bad-2 %; cases left out have no scored pixels
    # (empty) or must give no estimate at all (constant)
    **{f"hard_{case}_bad2_pct": Guard(value, floor=_HARD_FLOOR) for case, value in (
        ("textureless", 0.0), ("repetitive", 0.0), ("specular", 0.0),
        ("thin_limbs", 3.12), ("touching_border", 0.0), ("all_foreground", 0.03),
        ("one_pixel_silhouette", 0.0), ("grey_black_white_clothes", 0.0),
        ("blue_spill", 0.0), ("shadows", 0.0), ("sensor_noise", 0.79),
        ("brightness_contrast_mismatch", 0.0), ("vertical_misalignment_1px", 0.0),
        ("vertical_misalignment_2px", 0.0), ("saturated", 0.0), ("nan_inf", 0.0),
        ("tiny", 0.0))},
    # the walker's true relief from every pair, 360x288, over the object
    # (tests/render_server/test_bench.py); the renderer carving with the facing faces only
    # scored 28.85 dB / 0.911 at 22.5 deg and 28.29 dB / 0.910 at 45 deg
    "render_true_22.5deg_psnr_db": Guard(30.25, kind="psnr_db"),
    "render_true_22.5deg_ssim": Guard(0.9350, kind="ssim"),
    "render_true_45deg_psnr_db": Guard(28.89, kind="psnr_db"),
    "render_true_45deg_ssim": Guard(0.9287, kind="ssim"),
}


# ---------------------------------------------------------------------------- measurements
def bad2_pct(d: NDArray[np.float32], gt: NDArray[np.float32], valid: NDArray[np.bool_]) -> float:
    """% of ``valid`` pixels where ``d`` is more than 2 px off ``gt`` (missing = bad)."""
    return 100.0 * float(np.mean(~(np.abs(d[valid] - gt[valid]) <= 2.0)))


def walker720_bad2(scene: Any) -> tuple[float, float]:
    """(ours, SGBM_3WAY) bad-2 % over two 720x576 walker frames of tuning looks through the
    interlaced DV camera, both with the product's post-processing, on the same pixels."""
    import cv2

    from capture_client.stereo import FilterBankMatcher
    from capture_client.stereo.postprocess import postprocess
    from common.synthetic.groundtruth import stereo_sample

    bad, bad_sgbm, n = 0, 0, 0
    with FilterBankMatcher() as m:
        for look, pair, t in (("tee_jeans", "front", 0.4), ("flannel_check", "right", 1.1)):
            s = stereo_sample(scene, pair, t, size=(720, 576), look=look, seed=3)
            d = postprocess(m.match(s.left, s.right, s.min_disparity, s.max_disparity,
                                    s.silhouette), s.silhouette)
            num = -(-(s.max_disparity - s.min_disparity + 1) // 16) * 16
            sgbm = cv2.StereoSGBM_create(minDisparity=s.min_disparity, numDisparities=num,
                                         blockSize=5, P1=600, P2=2400, disp12MaxDiff=1,
                                         uniquenessRatio=10,
                                         mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
            ds = sgbm.compute(s.left, s.right).astype(np.float32) / 16.0
            ds[ds < s.min_disparity - 0.5] = np.nan
            ds = postprocess(ds, s.silhouette)
            v = s.valid
            bad += int(np.sum(~(np.abs(d[v] - s.disparity_gt[v]) <= 2.0)))
            bad_sgbm += int(np.sum(~(np.abs(ds[v] - s.disparity_gt[v]) <= 2.0)))
            n += int(v.sum())
    if n <= 40000:
        raise AssertionError(f"only {n} valid pixels on the walker guard frames")
    return 100.0 * bad / n, 100.0 * bad_sgbm / n


def hard_case_sample(scene: Any, case: str) -> Any:
    """The hard case's 96x96 front-pair frame the stereo hard-case tests score."""
    from common.synthetic.groundtruth import stereo_sample
    return stereo_sample(scene, "front", 0.7, size=(96, 96), hard_case=case)


def hard_case_bad2(s: Any, d: NDArray[np.float32]) -> float | None:
    """bad-2 % of disparity ``d`` of sample ``s`` after post-processing (None: no pixel
    has a usable truth)."""
    from capture_client.stereo.postprocess import postprocess
    mask = s.silhouette if s.silhouette.shape == s.left.shape[:2] else None
    v = s.valid if s.valid.shape == d.shape else np.zeros(d.shape, bool)
    if not v.any():
        return None
    return bad2_pct(postprocess(d, mask), s.disparity_gt, v)


def true_relief_quality(ctx: Any, azimuth_deg: float) -> Any:
    """``view_quality`` of the walker's ground-truth relief (every pair's face, 360x288, t
    0.5 s) seen at ``azimuth_deg``, over the object."""
    from common.scene import load_scene
    from common.synthetic.groundtruth import walker_for
    from render_server.bench import (
        SCENES,
        ground_truth_faces,
        object_region,
        truth_view,
        view_quality,
    )
    from render_server.render import ReliefRenderer, offscreen_target

    scene = load_scene(SCENES / "four_pairs.toml")
    w, h = 360, 288
    view, sil, gt = truth_view(scene, walker_for(scene), azimuth_deg, (w, h), 0.5)
    fbo = offscreen_target(ctx, w, h)
    fbo.use()
    r = ReliefRenderer(ctx, w, h, scene.box, background=scene.background.plate_bgr)
    try:
        r.set_faces(ground_truth_faces(scene, (w, h), 0.5))
        r.render(view)
        return view_quality(r.read_rgb()[..., ::-1].copy(), gt,
                            object_region(sil, r.read_depth_m()))
    finally:
        r.release()
        fbo.release()


# ---------------------------------------------------------------------------- the command
def _measure(names: list[str]) -> dict[str, float]:
    from capture_client.stereo import match
    from common.scene import default_scene_path, load_scene

    scene = load_scene(default_scene_path())
    out: dict[str, float] = {}
    want: Callable[[str], bool] = lambda name: any(name.startswith(p) for p in names)  # noqa: E731
    if want("walker720"):
        out["walker720_bad2_pct"] = walker720_bad2(scene)[0]
    for name in GUARDS:
        if name.startswith("hard_") and want(name):
            case = name[len("hard_"):-len("_bad2_pct")]
            s = hard_case_sample(scene, case)
            mask = s.silhouette if s.silhouette.shape == s.left.shape[:2] else None
            value = hard_case_bad2(s, match(s.left, s.right, s.min_disparity,
                                            s.max_disparity, mask))
            if value is not None:
                out[name] = value
    renders = [n for n in GUARDS if n.startswith("render_true_") and want(n)]
    if renders:
        import moderngl
        ctx = moderngl.create_standalone_context(backend="egl")
        for az in sorted({float(n.split("_")[2][:-3]) for n in renders}):
            q = true_relief_quality(ctx, az)
            out[f"render_true_{az:g}deg_psnr_db"] = q.psnr_db
            out[f"render_true_{az:g}deg_ssim"] = q.ssim
        ctx.release()
    return {k: v for k, v in out.items() if k in GUARDS and want(k)}


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("names", nargs="*", help="guard name prefixes (default: every guard)")
    ap.add_argument("--check", action="store_true",
                    help="exit 1 when a figure is past its limit or its record is stale")
    args = ap.parse_args(argv)
    figures = _measure(args.names or [""])
    bad = 0
    print(f"{'guard':44s} {'now':>9s} {'recorded':>9s} {'limit':>9s}")
    for name, value in figures.items():
        g = GUARDS[name]
        scale = max(abs(g.measured), 1.0 if g.kind == "error" else 0.0, 1e-9)
        note = "" if g.holds(value) else "  PAST THE LIMIT"
        if not note and abs(value - g.measured) > 0.02 * scale:
            note = "  stale record"
        bad += bool(note)
        print(f"{name:44s} {value:9.4f} {g.measured:9.4f} {g.limit:9.4f}{note}")
    return 1 if args.check and bad else 0


if __name__ == "__main__":
    # run as a script, this folder comes first on the path and its test folders (named
    # like the packages, without __init__.py) would shadow them: the repository root instead
    from pathlib import Path
    sys.path[0] = str(Path(__file__).resolve().parents[1])
    sys.exit(main(sys.argv[1:]))
