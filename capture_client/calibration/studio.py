"""``relief calibrate studio``: calibrate every pair from its own cameras, in one studio frame.

One command for the crew (deploy/README.md section 4): it reads every pair's cameras at
once while the board is walked round (capture), calibrates each pair from the views that
cover its image (``calibrate_views``), places every pair in the studio frame the origin
view defines and refines them together (registration), checks that pairs agree where they
see the same corner, and writes ``D/<pair>.json`` (the calibration the scene's
``calibration`` key points at, with ``world_from_left``) and ``D/report.json``. A pair with
too few or too poor views, one that cannot be linked to the others, or a studio whose pairs
disagree is refused with one line that names the pair and what to do (exit status 2), and
no calibration file is written. Where each pair's cameras hang on its own client PC,
``--pair P`` on every client PC at once captures that pair's views into
``D/<pair>.views.json`` (the trigger index ties them together), and ``--from-views`` on one
machine calibrates from those files. With synthetic sources that show the board
(``synthetic://front/left?board=charuco``) the report also holds each pair's error against
the true cameras.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2

from capture_client.calibrate import (
    STUDIO_BOARD,
    BoardSpec,
    CalibrationConfig,
    StereoCalibration,
    add_board_arguments,
    board_from_args,
    calibrate_views,
    with_world_pose,
)
from capture_client.calibration.capture import (
    CaptureConfig,
    StudioCollector,
    StudioViews,
    capture_studio,
    load_views,
    save_views,
)
from capture_client.calibration.check import cross_pair_check, truth_errors
from capture_client.calibration.registration import register
from capture_client.sources import SourceUri
from common.cliargs import summary
from common.errors import CalibrationError, ConfigError
from common.scene import SceneConfig, load_scene
from common.studio_frame import nominal_cameras, origin_board_pose, placement_order

#: a pair whose corners in the shared views are farther than this (px RMS) is refused
MAX_REGISTRATION_RMS_PX = 1.0
#: refuse the studio when two pairs place shared corners farther apart than this (p95, mm)
MAX_CROSS_PAIR_MM = 5.0


def min_views(target: int) -> int:
    """Views a pair needs at least when ``target`` were asked for: half, and never below 6."""
    return max(6, math.ceil(target / 2))


def _refuse_thin(face: str, views: StudioViews, need: int) -> None:
    kept = len(views.kept[face])
    if kept >= need:
        return
    c = views.counts[face]
    raise CalibrationError(
        f"pair '{face}': only {kept} usable board views (need {need}) in {views.frames} "
        f"frames (the board was found by one camera only in {c['one_camera']}, with too few "
        f"corners seen by both in {c['poor']}); check the pair's focus and the board flags, "
        f"then hold the board nearer the {face} pair, filling its view at varied tilts, and "
        f"run again")


def calibrate_pairs(views: StudioViews, board: BoardSpec, target: int,
                    max_rms_px: float) -> dict[str, StereoCalibration]:
    """Each pair's own calibration from its kept views (CalibrationError names a pair)."""
    need = min_views(target)
    out = {}
    for face in views.faces:
        _refuse_thin(face, views, need)
        cfg = CalibrationConfig(board=board, min_views=need, max_rms_px=max_rms_px,
                                zero_tangent=True)
        kept = views.kept[face]
        out[face] = calibrate_views([(v.left, v.right) for v in kept], views.size, cfg,
                                    names=[f"frame {v.index}" for v in kept], pair=face)
    return out


def _synthetic_truth(scene: SceneConfig) -> dict[str, Any] | None:
    """Every pair's true cameras when all of them are synthetic board sources."""
    if not all(SourceUri.parse(p.left).scheme == "synthetic" for p in scene.pairs):
        return None
    from capture_client.sources.synthetic_board import board_walk
    out = {}
    for pair in scene.pairs:
        cams = []
        for side, uri in (("left", pair.left), ("right", pair.right)):
            cams.append(board_walk(scene, pair.face, side, SourceUri.parse(uri)).camera)
        out[pair.face] = tuple(cams)
    return out


def views_from_files(scene: SceneConfig, folder: Path, board: BoardSpec,
                     capture: CaptureConfig) -> StudioViews:
    """The studio's views from every pair's ``<pair>.views.json`` in ``folder`` (each
    captured on its own client PC), grouped by trigger index as a live capture would."""
    faces = [p.face for p in scene.pairs]
    size = (scene.frames.width, scene.frames.height)
    nominal = nominal_cameras(scene)
    collector = StudioCollector(faces, size, {f: nominal[f][0].K for f in faces}, capture)
    merged = []
    for face in faces:
        path = folder / f"{face}.views.json"
        pair, got_size, views = load_views(path, board)
        if pair != face or got_size != size:
            raise ConfigError(f"holds pair '{pair}' at {got_size[0]}x{got_size[1]}, the scene "
                              f"wants '{face}' at {size[0]}x{size[1]}", file=str(path))
        merged += [(v.index, faces.index(face), v) for v in views]
    for _index, k, view in sorted(merged, key=lambda t: (t[0], t[1])):
        collector.add(faces[k], view)
    for face in faces:
        collector.end(face)
    return collector.result()


def run_studio(scene: SceneConfig, out_dir: Path, board: BoardSpec, capture: CaptureConfig,
               *, max_rms_px: float = 1.0, max_cross_mm: float = MAX_CROSS_PAIR_MM,
               progress: Any = print, from_views: bool = False) -> dict[str, Any]:
    """The whole command (module docstring); returns the report it wrote. ``from_views``:
    the pairs' views from ``out_dir/<pair>.views.json`` instead of their cameras."""
    if from_views:
        views = views_from_files(scene, out_dir, board, capture)
    else:
        views = asyncio.run(capture_studio(scene, board, capture, progress=progress))
    calibs = calibrate_pairs(views, board, capture.views, max_rms_px)
    if not views.origin:
        first = placement_order(views.faces)[0]
        raise CalibrationError(
            f"no origin view: the {' and '.join(first)} pairs never saw the board held still "
            f"for {capture.origin_frames} frames with only them seeing it. Stand the board "
            f"upright on its stand with its centre at the box centre, facing halfway between "
            f"the {' and '.join(first)} pairs, before walking it round, and run again")
    progress("pairs calibrated: " + ", ".join(f"{f} {c.rms_px:.3f} px ({c.views} views)"
                                              for f, c in calibs.items()))
    faces = list(views.faces)
    origin = [origin_board_pose(run.diagonal, scene.box, board.pattern_m)
              for run in views.origin]
    reg = register(faces, calibs, views, origin, min_links=max(3, capture.links // 2))
    for face, pose in reg.poses.items():
        if pose.rms_px > MAX_REGISTRATION_RMS_PX:
            raise CalibrationError(
                f"pair '{face}': its corners in the views it shares with other pairs are "
                f"{pose.rms_px:.2f} px RMS from where the studio solution puts them (limit "
                f"{MAX_REGISTRATION_RMS_PX} px): the pair moved during the capture, or its "
                f"cameras do not fire together. Fix the rig and run again")
    placed = {f: with_world_pose(reg.calibrations[f], reg.poses[f].R, reg.poses[f].t)
              for f in faces}
    check = cross_pair_check(placed, views.links, reg.boards)
    edges = views.edge_counts()
    truth = _synthetic_truth(scene)
    pairs: dict[str, Any] = {}
    for face in faces:
        c, pose = placed[face], reg.poses[face]
        entry: dict[str, Any] = {
            "rms_px": c.rms_px, "views": c.views, "pair_rms_px": calibs[face].rms_px,
            "rms_left_px": c.rms_left_px, "rms_right_px": c.rms_right_px,
            "coverage": views.coverage[face].fraction,
            "registration_rms_px": pose.rms_px,
            "position_sigma_mm": pose.position_sigma_mm,
            "rotation_sigma_deg": pose.rotation_sigma_deg,
            "shared_views": {(b if a == face else a): n for (a, b), n in edges.items()
                             if face in (a, b)},
            "centre_m": pose.centre_m.tolist(), "baseline_mm": c.baseline_m * 1e3,
            "vergence_deg": c.vergence_deg, "file": f"{face}.json", "calibration_id": c.id}
        if truth is not None:
            entry["truth"] = truth_errors(c, *truth[face])
        pairs[face] = entry
    report: dict[str, Any] = {
        "scene": str(scene.source_path) if scene.source_path else scene.name,
        "board": board.to_dict(), "image_size": list(views.size), "frames": views.frames,
        "origin": {"board_centre_m": list(scene.box.centre_m),
                   "frames_per_placement": capture.origin_frames,
                   "placements": [{"facing_between": list(run.diagonal),
                                   "seen_by": list(run.views)} for run in views.origin]},
        "pairs": pairs, "registration_rms_px": reg.rms_px,
        "shared_views": len(views.links),
        # null for a one-pair studio: no corner is seen by two pairs
        "cross_pair_mm_p95": check.mm_p95 if check.points else None,
        "cross_pair_mm_max": check.mm_max if check.points else None,
        "cross_pair_points": check.points,
        "cross_pair_mm_p95_by_pairs": {f"{a}-{b}": v
                                       for (a, b), v in check.per_edge_mm_p95.items()},
        "cross_pair_corner_mm_p95": check.corner_mm_p95 if check.points else None,
        "ok": bool(check.points == 0 or check.mm_p95 <= max_cross_mm)}
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "report.json").write_text(json.dumps(report, indent=2))
    if check.points and not check.mm_p95 <= max_cross_mm:
        raise CalibrationError(
            f"pairs disagree: a board corner seen by two pairs is placed {check.mm_p95:.1f} mm "
            f"apart (p95; limit {max_cross_mm} mm), worst between {check.worst_pair()}; a pair "
            f"moved during the capture or the board is not flat. Calibration files not "
            f"written; see {out_dir / 'report.json'} and run again")
    for face in faces:
        placed[face].save(out_dir / f"{face}.json")
    return report


def _print_summary(report: dict[str, Any], out_dir: Path) -> None:
    print(f"{'pair':<7}{'views':>6}{'rms px':>8}{'reg px':>8}{'sigma mm':>10}"
          f"{'sigma deg':>10}" + ("  truth mm / deg" if any(
              "truth" in p for p in report["pairs"].values()) else ""))
    for face, p in report["pairs"].items():
        line = (f"{face:<7}{p['views']:>6}{p['rms_px']:>8.3f}{p['registration_rms_px']:>8.3f}"
                f"{p['position_sigma_mm']:>10.2f}{p['rotation_sigma_deg']:>10.4f}")
        if "truth" in p:
            line += f"  {p['truth']['position_error_mm']:.2f} / " \
                    f"{p['truth']['rotation_error_deg']:.4f}"
        print(line)
    if report["cross_pair_points"]:
        print(f"cross-pair check: shared corners {report['cross_pair_points']}, p95 "
              f"{report['cross_pair_mm_p95']:.2f} mm, max {report['cross_pair_mm_max']:.2f} mm")
    else:
        print("cross-pair check: no corner seen by two pairs (a one-pair studio)")
    print(f"wrote {out_dir}/<pair>.json and {out_dir / 'report.json'}; point each pair's "
          f"'calibration' key in the scene at its file")


def main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="relief calibrate studio", description=summary(__doc__))
    parser.add_argument("--scene", help="the studio's scene TOML (required)")
    parser.add_argument("--out-dir", type=Path,
                        help="folder for <pair>.json and report.json (required)")
    parser.add_argument("--views", type=int, default=CaptureConfig().views,
                        help="board views to keep per pair (a pair with fewer than half is "
                             "refused)")
    parser.add_argument("--links", type=int, default=CaptureConfig().links,
                        help="shared views wanted between two neighbouring pairs")
    parser.add_argument("--origin-frames", type=int, default=CaptureConfig().origin_frames,
                        help="frames the board is held still at the origin")
    parser.add_argument("--max-rms-px", type=float, default=1.0,
                        help="refuse a pair above this reprojection error")
    parser.add_argument("--max-cross-mm", type=float, default=MAX_CROSS_PAIR_MM,
                        help="refuse when two pairs place a shared corner farther apart (p95)")
    parser.add_argument("--pair", default=None,
                        help="capture only this pair's cameras (on its own client PC, all "
                             "pairs at once) into OUT_DIR/<pair>.views.json, until they end, "
                             "--seconds pass or Ctrl-C")
    parser.add_argument("--seconds", type=float, default=None,
                        help="with --pair: stop capturing after this long")
    parser.add_argument("--from-views", action="store_true",
                        help="calibrate from every pair's OUT_DIR/<pair>.views.json "
                             "instead of reading cameras")
    parser.add_argument("--print-board", type=Path, default=None, metavar="PNG",
                        help="write the board (the board flags) as an image to print at "
                             "--dpi, and exit")
    parser.add_argument("--dpi", type=float, default=150.0, help="with --print-board")
    add_board_arguments(parser, STUDIO_BOARD)
    args = parser.parse_args(list(argv))
    if args.print_board is not None:
        board = board_from_args(args)
        px = max(20, round(board.square_m / 0.0254 * args.dpi))
        image, _margin = board.print_image(px)
        if not cv2.imwrite(str(args.print_board), image):
            raise ConfigError("cannot write the board image", file=str(args.print_board))
        w_mm, h_mm = (image.shape[1] / px * board.square_m * 1e3,
                      image.shape[0] / px * board.square_m * 1e3)
        print(f"wrote {args.print_board}: print it at {args.dpi:g} dpi, {w_mm:.0f} x "
              f"{h_mm:.0f} mm with the margin; squares must measure {board.square_m * 1e3:g} "
              f"mm, markers {board.marker_m * 1e3:g} mm (check with a ruler)")
        return 0
    if args.scene is None or args.out_dir is None:
        parser.error("--scene and --out-dir are required")
    if args.views < 3 or args.links < 1 or args.origin_frames < 1:
        raise CalibrationError("--views must be at least 3, --links and --origin-frames at "
                               "least 1")
    scene = load_scene(args.scene)
    board = board_from_args(args)
    capture = CaptureConfig(views=args.views, links=args.links,
                            origin_frames=args.origin_frames)

    def progress(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    if args.pair is not None:
        if args.from_views:
            raise ConfigError("--pair captures one pair's views, --from-views calibrates "
                              "from them: give one of the two")
        face = scene.pair(args.pair).face
        views = asyncio.run(capture_studio(scene, board, capture, progress=progress,
                                           only=face, seconds=args.seconds))
        assert views.recorded is not None
        args.out_dir.mkdir(parents=True, exist_ok=True)
        path = args.out_dir / f"{face}.views.json"
        save_views(path, face, views.recorded[face], views.size, board)
        print(f"wrote {path}: {len(views.recorded[face])} frames with the board in "
              f"{views.frames} frames; copy it to the machine that runs 'relief calibrate "
              f"studio --from-views'")
        return 0
    report = run_studio(scene, args.out_dir, board, capture, max_rms_px=args.max_rms_px,
                        max_cross_mm=args.max_cross_mm, progress=progress,
                        from_views=args.from_views)
    _print_summary(report, args.out_dir)
    return 0
