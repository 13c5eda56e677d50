"""The crew's check of a studio calibration: do two pairs put the same board corner at the
same place?

For every frame two pairs saw together, each pair on its own places the board: its pose
fitted to that pair's two cameras only (their calibration and studio pose fixed), so each
pair says where every corner is from its own views. The distance between the two pairs'
positions of one corner is what the render server would see as a seam between their
reliefs; ``cross_pair_check`` collects it over all shared corners (p95, max, per pair of
pairs). It also gives, for reference, the distance between the corners each pair
triangulates from its two cameras alone (one corner at a time, so it carries the 6-degree
rig's depth noise, not only the calibration's error). For the synthetic studio,
``truth_errors`` compares each pair's recovered cameras with the true ones.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from capture_client.calibrate import BoardView, StereoCalibration
from capture_client.calibration.capture import LinkView
from capture_client.calibration.registration import dist5, project, rodrigues
from common.camera import PinholeCamera
from common.studio_frame import BoardPose

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class CrossPairCheck:
    """Distances (mm) between two pairs' positions of the same board corner: p95 and max
    over every shared corner, p95 per pair of pairs, how many corners, and the same p95
    for corners each pair triangulates from its two cameras alone."""

    mm_p95: float
    mm_max: float
    points: int
    per_edge_mm_p95: dict[tuple[str, str], float]
    corner_mm_p95: float

    def worst_pair(self) -> str | None:
        if not self.per_edge_mm_p95:
            return None
        (a, b), _ = max(self.per_edge_mm_p95.items(), key=lambda kv: kv[1])
        return f"{a}-{b}"


def _fit_board(calib: StereoCalibration, left: BoardView, right: BoardView,
               start: BoardPose) -> BoardPose:
    """The board's world pose from one pair's two cameras alone."""
    cams = calib.cameras()
    X_b = np.concatenate([left.object_m, right.object_m]).astype(np.float64)
    uv = np.concatenate([left.image_px, right.image_px]).astype(np.float64)
    n_l = len(left.ids)
    R_c = np.stack([cams[0].R] * n_l + [cams[1].R] * (len(X_b) - n_l))
    t_c = np.stack([cams[0].t] * n_l + [cams[1].t] * (len(X_b) - n_l))
    K = np.stack([cams[0].K] * n_l + [cams[1].K] * (len(X_b) - n_l))
    D = np.stack([dist5(cams[0].dist)] * n_l + [dist5(cams[1].dist)] * (len(X_b) - n_l))

    def residuals(x: F64) -> F64:
        R = rodrigues(x[None, :3])[0]
        X_w = X_b @ R.T + x[3:]
        X_c = np.einsum("nij,nj->ni", R_c, X_w) + t_c
        return (project(X_c, K, D) - uv).ravel()

    x0 = np.concatenate([cv2.Rodrigues(start.R)[0].reshape(3), start.t])
    x = least_squares(residuals, x0, loss="huber", f_scale=0.5, x_scale="jac").x
    return BoardPose(R=rodrigues(x[None, :3])[0], t=x[3:])


def _triangulate(calib: StereoCalibration, left: BoardView, right: BoardView
                 ) -> dict[int, F64]:
    """World point of every corner both cameras of the pair found, from those two alone."""
    common, il, ir = np.intersect1d(left.ids, right.ids, return_indices=True)
    if len(common) == 0:
        return {}
    cam_l, cam_r = calib.cameras()
    nl = cv2.undistortPoints(left.image_px[il].reshape(-1, 1, 2).astype(np.float64),
                             cam_l.K, cam_l.dist).reshape(-1, 2)
    nr = cv2.undistortPoints(right.image_px[ir].reshape(-1, 1, 2).astype(np.float64),
                             cam_r.K, cam_r.dist).reshape(-1, 2)
    P_l = np.column_stack([cam_l.R, cam_l.t])
    P_r = np.column_stack([cam_r.R, cam_r.t])
    X = cv2.triangulatePoints(P_l, P_r, nl.T, nr.T)
    X = (X[:3] / X[3]).T
    return {int(i): X[k] for k, i in enumerate(common)}


def cross_pair_check(calibs: Mapping[str, StereoCalibration], links: list[LinkView],
                     boards: Mapping[int, BoardPose]) -> CrossPairCheck:
    """The check of the module docstring over the shared views ``links``; ``calibs`` carry
    each pair's studio pose, ``boards`` the adjustment's board poses (starting points)."""
    dists: list[float] = []
    corner_dists: list[float] = []
    per_edge: dict[tuple[str, str], list[float]] = {}
    faces = list(calibs)
    for link in links:
        placed: dict[str, dict[int, F64]] = {}
        triangulated: dict[str, dict[int, F64]] = {}
        for face, view in link.views.items():
            assert view.left is not None and view.right is not None
            pose = _fit_board(calibs[face], view.left, view.right, boards[link.index])
            ids = np.union1d(view.left.ids, view.right.ids)
            obj = {int(i): p for i, p in zip(view.left.ids, view.left.object_m, strict=True)}
            obj.update({int(i): p for i, p in zip(view.right.ids, view.right.object_m,
                                                   strict=True)})
            placed[face] = {int(i): pose.R @ np.asarray(obj[int(i)], float) + pose.t
                            for i in ids}
            triangulated[face] = _triangulate(calibs[face], view.left, view.right)
        names = sorted(placed, key=faces.index)
        for k, a in enumerate(names):
            for b in names[k + 1:]:
                shared = set(placed[a]) & set(placed[b])
                d = [float(np.linalg.norm(placed[a][i] - placed[b][i])) * 1e3 for i in shared]
                dists += d
                per_edge.setdefault((a, b), []).extend(d)
                both = set(triangulated[a]) & set(triangulated[b])
                corner_dists += [float(np.linalg.norm(triangulated[a][i] - triangulated[b][i]))
                                 * 1e3 for i in both]
    if not dists:
        nan = float("nan")
        return CrossPairCheck(nan, nan, 0, {}, nan)
    return CrossPairCheck(
        mm_p95=float(np.percentile(dists, 95)), mm_max=float(np.max(dists)), points=len(dists),
        per_edge_mm_p95={e: float(np.percentile(d, 95)) for e, d in per_edge.items()},
        corner_mm_p95=float(np.percentile(corner_dists, 95)) if corner_dists else float("nan"))


def rotation_angle_deg(Ra: F64, Rb: F64) -> float:
    """Angle (deg) of the rotation between two orientations."""
    c = (np.trace(Ra @ Rb.T) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def truth_errors(calib: StereoCalibration, left: PinholeCamera,
                 right: PinholeCamera) -> dict[str, float]:
    """How far a pair's recovered cameras are from the true ones: camera centres (mm),
    orientations (deg), focal lengths (%) and principal points (px)."""
    rec_l, rec_r = calib.cameras()
    out = {}
    for name, rec, true in (("", rec_l, left), ("right_", rec_r, right)):
        out[f"{name}position_error_mm"] = float(np.linalg.norm(rec.centre_m - true.centre_m)
                                                * 1e3)
        out[f"{name}rotation_error_deg"] = rotation_angle_deg(rec.R, true.R)
        out[f"{name}focal_error_pct"] = float((rec.K[0, 0] / true.K[0, 0] - 1) * 100)
        out[f"{name}principal_error_px"] = float(np.linalg.norm(rec.K[:2, 2] - true.K[:2, 2]))
    return out
