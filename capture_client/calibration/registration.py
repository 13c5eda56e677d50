"""Every pair's pose in the studio frame, and one bundle adjustment of the whole studio.

Each pair is first calibrated on its own (OpenCV: intrinsics, left -> right). The origin
placements (the board held still at the poses ``common.studio_frame`` defines) give the
origin pairs' poses in the studio (``X_l = R X_w + t``); every frame two pairs saw together
gives one pair's pose from the other's (a pose graph walked outwards from the origin). Then
everything is refined together, the origin boards held fixed: every camera's focal lengths,
principal point and radial distortion (k1, k2), every pair's left -> right extrinsics and
studio pose, and the board's pose at every trigger index any pair kept, by minimising the
reprojection error of every corner in every camera that saw it (Levenberg-Marquardt on the
sparse normal equations, solved exactly: scipy's ``least_squares`` with a sparse Jacobian
solves its steps inexactly (LSMR) and crept for hundreds of iterations on this problem;
Jacobian by grouped central differences, a Huber loss against a stray corner). A view at the
box seen by two pairs pins each camera's pointing much better than the pair's own views
could, so this is where the principal points and the poses settle together. The result
carries each pose's uncertainty (the Gauss-Newton covariance at the solution) and each
pair's reprojection RMS.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, replace

import cv2
import numpy as np
import scipy.sparse
from numpy.typing import NDArray

from capture_client.calibrate import BoardView, StereoCalibration
from capture_client.calibration.capture import LinkView, StudioViews
from capture_client.calibration.views import PairView, mean_view
from common.errors import CalibrationError
from common.studio_frame import BoardPose

log = logging.getLogger(__name__)

F64 = NDArray[np.float64]
#: a corner this far (px) from where the solution puts it counts less (Huber)
HUBER_PX = 0.5


@dataclass(frozen=True)
class PairPose:
    """A pair's left camera in the studio frame (``X_l = R X_w + t``) with its uncertainty
    (1 sigma of the camera centre, mm, and of the orientation, deg) and the RMS (px) of its
    corners in the shared views after the adjustment."""

    R: F64
    t: F64
    position_sigma_mm: float
    rotation_sigma_deg: float
    rms_px: float
    observations: int

    @property
    def centre_m(self) -> F64:
        return -self.R.T @ self.t


@dataclass(frozen=True)
class Registration:
    """The adjusted studio: every pair's calibration (intrinsics and extrinsics refined, the
    studio pose not yet set), its pose, the board's pose at every adjusted trigger index,
    the overall RMS (px) and the adjustment's iterations."""

    calibrations: dict[str, StereoCalibration]
    poses: dict[str, PairPose]
    boards: dict[int, BoardPose]
    rms_px: float
    iterations: int


def rodrigues(r: F64) -> F64:
    """Rotation matrices (N, 3, 3) of rotation vectors (N, 3)."""
    theta = np.linalg.norm(r, axis=1)
    safe = np.where(theta > 1e-12, theta, 1.0)
    k = r / safe[:, None]
    K = np.zeros((len(r), 3, 3))
    K[:, 0, 1], K[:, 0, 2] = -k[:, 2], k[:, 1]
    K[:, 1, 0], K[:, 1, 2] = k[:, 2], -k[:, 0]
    K[:, 2, 0], K[:, 2, 1] = -k[:, 1], k[:, 0]
    s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
    R = np.eye(3)[None] + s * K + (1 - c) * (K @ K)
    small = theta <= 1e-12
    if np.any(small):
        R[small] = np.eye(3)
    return R


def project(X_c: F64, K: F64, dist: F64) -> F64:
    """OpenCV's pinhole + (k1, k2, p1, p2, k3) projection of camera points (N, 3) with
    per-point K (N, 3, 3) and dist (N, 5); pixels (N, 2)."""
    z = X_c[:, 2]
    x, y = X_c[:, 0] / z, X_c[:, 1] / z
    k1, k2, p1, p2, k3 = (dist[:, i] for i in range(5))
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    u = K[:, 0, 0] * xd + K[:, 0, 1] * yd + K[:, 0, 2]
    v = K[:, 1, 1] * yd + K[:, 1, 2]
    return np.stack([u, v], axis=1)


def dist5(d: F64) -> F64:
    out = np.zeros(5)
    flat = np.asarray(d, float).reshape(-1)[:5]
    out[:len(flat)] = flat
    return out


def _pnp(view: BoardView, K: F64, dist: F64) -> tuple[F64, F64]:
    """Camera-from-board (R, t) of one view."""
    obj = view.object_m.astype(np.float64)
    img = view.image_px.astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist)
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    return R, tvec.reshape(3)


def _compose(a: tuple[F64, F64], b: tuple[F64, F64]) -> tuple[F64, F64]:
    """a o b for transforms X' = R X + t."""
    return a[0] @ b[0], a[0] @ b[1] + a[1]


def _inverse(a: tuple[F64, F64]) -> tuple[F64, F64]:
    return a[0].T, -a[0].T @ a[1]


def initial_poses(faces: list[str], calibs: Mapping[str, StereoCalibration],
                  origin: Mapping[str, tuple[BoardView, BoardPose]],
                  links: list[LinkView], min_links: int) -> dict[str, tuple[F64, F64]]:
    """Left-from-world (R, t) of every pair: the origin pairs from their left view of an
    origin board and its known pose, the others walked out from them through the shared
    views. Raises CalibrationError naming a pair no chain of at least ``min_links`` shared
    views reaches."""
    poses = {f: _compose(_pnp(v, calibs[f].K1, calibs[f].dist1), _inverse((pose.R, pose.t)))
             for f, (v, pose) in origin.items()}
    origin_names = " and ".join(f"'{f}'" for f in origin)
    pnp: dict[tuple[int, str], tuple[F64, F64]] = {}
    for j, link in enumerate(links):
        for face, view in link.views.items():
            assert view.left is not None
            pnp[(j, face)] = _pnp(view.left, calibs[face].K1, calibs[face].dist1)
    counts: dict[tuple[str, str], list[int]] = {}
    for j, link in enumerate(links):
        names = list(link.views)
        for a in names:
            for b in names:
                if a != b:
                    counts.setdefault((a, b), []).append(j)
    changed = True
    while changed:
        changed = False
        for (a, b), js in sorted(counts.items(), key=lambda kv: -len(kv[1])):
            if a in poses and b not in poses and len(js) >= min_links:
                # each shared view gives b's pose; take the one nearest the others' median
                cands = [_compose(_compose(pnp[(j, b)], _inverse(pnp[(j, a)])), poses[a])
                         for j in js]
                centres = np.array([-R.T @ t for R, t in cands])
                med = np.median(centres, axis=0)
                poses[b] = cands[int(np.argmin(np.linalg.norm(centres - med, axis=1)))]
                changed = True
    missing = [f for f in faces if f not in poses]
    if missing:
        f = missing[0]
        best = max((len(js) for (a, b), js in counts.items() if f in (a, b)), default=0)
        raise CalibrationError(
            f"pair '{f}' cannot be placed in the studio: it shares at most {best} board views "
            f"with any other pair (need {min_links}, by a chain of pairs reaching the origin "
            f"pair {origin_names}). Hold the board between the {f} pair and a neighbouring "
            f"pair, facing both, and run again")
    return poses



#: parameters per pair: studio pose (6), left -> right (6), left and right camera (fx, fy,
#: cx, cy, k1, k2 each)
PAIR_PARAMS = 24
BOARD_PARAMS = 6


@dataclass
class _Studio:
    """The adjustment's observations and fixed parts, flattened: per corner its pair,
    board slot (the last slots are the fixed origin boards), camera side, board point,
    pixel."""

    pair: NDArray[np.intp]
    board: NDArray[np.intp]
    side: NDArray[np.intp]
    X_b: F64
    uv: F64
    dist_fixed: F64       # (P, 2, 5): p1, p2, k3 as the pair calibration left them
    fixed: list[BoardPose]  # the origin placements' boards, in slots n_boards, n_boards + 1..
    n_pairs: int
    n_boards: int

    def unpack(self, x: F64) -> tuple[F64, F64, F64, F64, F64, F64, F64]:
        P, B = self.n_pairs, self.n_boards
        xp = x[:PAIR_PARAMS * P].reshape(P, PAIR_PARAMS)
        xb = x[PAIR_PARAMS * P:].reshape(B, BOARD_PARAMS)
        Rb = np.concatenate([rodrigues(xb[:, :3]), np.stack([p.R for p in self.fixed])])
        tb = np.concatenate([xb[:, 3:], np.stack([p.t for p in self.fixed])])
        intr = xp[:, 12:].reshape(P, 2, 6)
        return rodrigues(xp[:, :3]), xp[:, 3:6], rodrigues(xp[:, 6:9]), xp[:, 9:12], intr, \
            Rb, tb

    def residuals(self, x: F64) -> F64:
        """Reprojection errors (2 N,) px: u, v of every corner."""
        Rp, tp, Rs, Ts, intr, Rb, tb = self.unpack(x)
        X_w = np.einsum("nij,nj->ni", Rb[self.board], self.X_b) + tb[self.board]
        X_c = np.einsum("nij,nj->ni", Rp[self.pair], X_w) + tp[self.pair]
        right = self.side == 1
        X_c[right] = np.einsum("nij,nj->ni", Rs[self.pair[right]], X_c[right]) \
            + Ts[self.pair[right]]
        cam = intr[self.pair, self.side]                       # N, 6
        K = np.zeros((len(cam), 3, 3))
        K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2] = cam[:, 0], cam[:, 1], cam[:, 2], \
            cam[:, 3]
        K[:, 2, 2] = 1.0
        D = self.dist_fixed[self.pair, self.side].copy()
        D[:, 0], D[:, 1] = cam[:, 4], cam[:, 5]
        return (project(X_c, K, D) - self.uv).ravel()

    def jacobian(self, x: F64, f0: F64) -> scipy.sparse.csr_matrix:
        """Sparse Jacobian by central differences, one evaluation pair per parameter slot:
        the same slot of every pair (their corners are disjoint) and of every board (each
        corner has one board) move together."""
        P = self.n_pairs
        rows_pair = np.repeat(self.pair, 2)
        board2 = np.repeat(self.board, 2)
        free = board2 < self.n_boards
        data, rows, cols = [], [], []
        n_rows = len(f0)
        all_rows = np.arange(n_rows)
        for k in range(PAIR_PARAMS):
            c = PAIR_PARAMS * np.arange(P) + k
            h = 1e-6 * (1 + np.abs(x[c]))
            xp, xm = x.copy(), x.copy()
            xp[c] += h
            xm[c] -= h
            d = (self.residuals(xp) - self.residuals(xm)) / (2 * h[rows_pair])
            data.append(d)
            rows.append(all_rows)
            cols.append(c[rows_pair])
        base = PAIR_PARAMS * P
        for k in range(BOARD_PARAMS):
            c = base + BOARD_PARAMS * np.arange(self.n_boards) + k
            h = 1e-6 * (1 + np.abs(x[c]))
            xp, xm = x.copy(), x.copy()
            xp[c] += h
            xm[c] -= h
            d = (self.residuals(xp) - self.residuals(xm))[free] / (2 * h[board2[free]])
            data.append(d)
            rows.append(all_rows[free])
            cols.append(c[board2[free]])
        return scipy.sparse.csr_matrix((np.concatenate(data), (np.concatenate(rows),
                                                               np.concatenate(cols))),
                                       shape=(n_rows, len(x)))


def _huber(err: F64) -> tuple[float, F64]:
    """Huber cost of per-corner errors (px) and the IRLS weight of each."""
    w = np.where(err <= HUBER_PX, 1.0, HUBER_PX / np.maximum(err, 1e-12))
    cost = np.where(err <= HUBER_PX, 0.5 * err * err, HUBER_PX * (err - 0.5 * HUBER_PX))
    return float(cost.sum()), w


def _levenberg_marquardt(studio: _Studio, x0: F64, max_iter: int = 40
                         ) -> tuple[F64, F64, int]:
    """Minimise the Huber cost of ``studio``'s reprojection errors from ``x0``; returns the
    solution, its normal matrix J^T W J and the iterations taken."""
    x = x0.copy()
    lam = 1e-4
    r = studio.residuals(x)
    cost, w = _huber(np.hypot(r[0::2], r[1::2]))
    iterations = 0
    while iterations < max_iter:
        iterations += 1
        J = studio.jacobian(x, r)
        ww = np.repeat(w, 2)
        Jw = scipy.sparse.diags(np.sqrt(ww)) @ J
        A = (Jw.T @ Jw).toarray()
        g = Jw.T @ (np.sqrt(ww) * r)
        diag = np.maximum(np.diag(A), 1e-12)
        improved = False
        for _ in range(12):
            try:
                dx = np.linalg.solve(A + lam * np.diag(diag), -g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            x_new = x + dx
            r_new = studio.residuals(x_new)
            cost_new, w_new = _huber(np.hypot(r_new[0::2], r_new[1::2]))
            if np.isfinite(cost_new) and cost_new < cost:
                improved = True
                break
            lam *= 10
        if not improved:
            break
        gain = (cost - cost_new) / max(cost, 1e-12)
        x, r, cost, w = x_new, r_new, cost_new, w_new
        lam = max(lam / 10, 1e-9)
        if gain < 1e-10:
            break
    J = studio.jacobian(x, r)
    Jw = scipy.sparse.diags(np.sqrt(np.repeat(w, 2))) @ J
    A = (Jw.T @ Jw).toarray()
    return x, A, iterations


def _pair_vector(calib: StereoCalibration, pose: tuple[F64, F64]) -> F64:
    def cam(K: F64, d: F64) -> list[float]:
        d5 = dist5(d)
        return [K[0, 0], K[1, 1], K[0, 2], K[1, 2], d5[0], d5[1]]
    return np.concatenate([cv2.Rodrigues(pose[0])[0].reshape(3), pose[1],
                           cv2.Rodrigues(calib.R)[0].reshape(3), calib.T.reshape(3),
                           cam(calib.K1, calib.dist1), cam(calib.K2, calib.dist2)])


def _refined_calibration(calib: StereoCalibration, xp: F64, dist_fixed: F64,
                         rms_px: float) -> StereoCalibration:
    """The pair's calibration with the adjusted intrinsics and extrinsics (rectification
    recomputed; the studio pose is set later)."""
    Ks, Ds = [], []
    for s in range(2):
        fx, fy, cx, cy, k1, k2 = xp[12 + 6 * s:18 + 6 * s]
        Ks.append(np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]))
        d = dist_fixed[s].copy()
        d[0], d[1] = k1, k2
        Ds.append(d)
    R = rodrigues(xp[None, 6:9])[0]
    T = xp[9:12].copy()
    Tx = np.array([[0, -T[2], T[1]], [T[2], 0, -T[0]], [-T[1], T[0], 0]])
    E = Tx @ R
    F = np.linalg.inv(Ks[1]).T @ E @ np.linalg.inv(Ks[0])
    R1, R2, P1, P2, Q, _r1, _r2 = cv2.stereoRectify(Ks[0], Ds[0], Ks[1], Ds[1],
                                                    calib.image_size, R, T.reshape(3, 1),
                                                    flags=0, alpha=calib.alpha)
    return replace(calib, K1=Ks[0], dist1=Ds[0], K2=Ks[1], dist2=Ds[1], R=R, T=T, E=E,
                   F=F / F[2, 2] if abs(F[2, 2]) > 1e-12 else F, R1=R1, R2=R2, P1=P1, P2=P2,
                   Q=Q, rms_px=rms_px)


def register(faces: list[str], calibs: Mapping[str, StereoCalibration], views: StudioViews,
             origin_poses: list[BoardPose], *, min_links: int = 4) -> Registration:
    """The adjusted studio from the capture's views (module docstring); ``origin_poses``:
    where each of ``views.origin``'s placements puts the board."""
    if not views.origin:
        raise CalibrationError("no origin view")
    # each placement's views, averaged per camera over its still run
    origin: list[tuple[BoardPose, dict[str, tuple[BoardView | None, BoardView | None]]]] = [
        (pose, {f: (mean_view([v.left for v in run_views if v.left is not None]),
                    mean_view([v.right for v in run_views if v.right is not None]))
                for f, run_views in run.views.items()})
        for pose, run in zip(origin_poses, views.origin, strict=True)]
    first: dict[str, tuple[BoardView, BoardPose]] = {}
    for pose, seen_by in origin:
        for f, (lv, _rv) in seen_by.items():
            if lv is not None and len(lv.ids) >= 4:
                first.setdefault(f, (lv, pose))
    origin_run = {v.index for run in views.origin for vs in run.views.values() for v in vs}
    links = views.links
    init = initial_poses(faces, calibs, first, links, min_links)
    # every (pair, trigger index) view: the kept ones and the shared ones, once each
    seen: dict[tuple[str, int], PairView] = {}
    for face in faces:
        for v in views.kept[face]:
            if v.index not in origin_run:
                seen[(face, v.index)] = v
    for link in links:
        for face, v in link.views.items():
            seen[(face, link.index)] = v
    indices = sorted({i for _f, i in seen})
    slot = {i: k for k, i in enumerate(indices)}
    # a board's first pose: from the pair of most corners that saw it
    board_x = np.zeros((len(indices), BOARD_PARAMS))
    best: dict[int, int] = {}
    for (face, index), v in seen.items():
        assert v.left is not None
        n = len(v.left.ids)
        if n <= best.get(index, -1):
            continue
        best[index] = n
        c = calibs[face]
        R, t = _compose(_inverse(init[face]), _pnp(v.left, c.K1, c.dist1))
        board_x[slot[index]] = np.concatenate([cv2.Rodrigues(R)[0].reshape(3), t])
    pair, board, side, X_b, uv = [], [], [], [], []

    def add(p: int, b: int, s: int, view: BoardView) -> None:
        n = len(view.ids)
        pair.append(np.full(n, p))
        board.append(np.full(n, b))
        side.append(np.full(n, s))
        X_b.append(view.object_m.astype(np.float64))
        uv.append(view.image_px.astype(np.float64))

    B = len(indices)
    for k, (_pose, seen_by) in enumerate(origin):
        for face, (lv, rv) in seen_by.items():
            for s, view in ((0, lv), (1, rv)):
                if view is not None and len(view.ids) >= 4:
                    add(faces.index(face), B + k, s, view)
    for (face, index), v in seen.items():
        assert v.left is not None and v.right is not None
        add(faces.index(face), slot[index], 0, v.left)
        add(faces.index(face), slot[index], 1, v.right)
    dist_fixed = np.stack([np.stack([dist5(calibs[f].dist1), dist5(calibs[f].dist2)])
                           for f in faces])
    studio = _Studio(pair=np.concatenate(pair).astype(np.intp),
                     board=np.concatenate(board).astype(np.intp),
                     side=np.concatenate(side).astype(np.intp), X_b=np.concatenate(X_b),
                     uv=np.concatenate(uv), dist_fixed=dist_fixed,
                     fixed=[pose for pose, _seen in origin],
                     n_pairs=len(faces), n_boards=B)
    x0 = np.concatenate([_pair_vector(calibs[f], init[f]) for f in faces]
                        + [board_x.ravel()])
    x, A, iterations = _levenberg_marquardt(studio, x0)
    r = studio.residuals(x)
    err = np.hypot(r[0::2], r[1::2])
    dof = max(1, len(r) - len(x))
    try:
        cov = np.linalg.inv(A) * float(r @ r) / dof
    except np.linalg.LinAlgError:
        cov = np.full(A.shape, np.nan)
    Rp, tp, _Rs, _Ts, _intr, Rb, tb = studio.unpack(x)
    poses, refined = {}, {}
    for i, f in enumerate(faces):
        mine = studio.pair == i
        rms = float(np.sqrt(np.mean(err[mine] ** 2)))
        sl = slice(PAIR_PARAMS * i, PAIR_PARAMS * i + 6)
        pos_sigma, rot_sigma = _pose_sigma(x[sl], cov[sl, sl])
        poses[f] = PairPose(R=Rp[i], t=tp[i], position_sigma_mm=pos_sigma * 1e3,
                            rotation_sigma_deg=rot_sigma, rms_px=rms,
                            observations=int(mine.sum()))
        refined[f] = _refined_calibration(calibs[f], x[PAIR_PARAMS * i:PAIR_PARAMS * (i + 1)],
                                          dist_fixed[i], rms)
    boards = {i: BoardPose(R=Rb[slot[i]], t=tb[slot[i]]) for i in indices}
    rms_all = float(np.sqrt(np.mean(err ** 2)))
    log.info("studio adjustment: %d pairs, %d board poses, %d corners, rms %.3f px, %d "
             "iterations", len(faces), B, len(err), rms_all, iterations)
    return Registration(calibrations=refined, poses=poses, boards=boards, rms_px=rms_all,
                        iterations=iterations)


def _pose_sigma(x: F64, cov: F64) -> tuple[float, float]:
    """1 sigma of the camera centre (m) and orientation (deg) of pose parameters ``x``
    (rvec, t) with covariance ``cov`` (6 x 6)."""
    def centre(v: F64) -> F64:
        R = rodrigues(v[None, :3])[0]
        return -R.T @ v[3:]
    J = np.zeros((3, 6))
    h = 1e-6
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        J[:, k] = (centre(x + d) - centre(x - d)) / (2 * h)
    pos = float(np.sqrt(max(0.0, np.trace(J @ cov @ J.T))))
    rot = float(np.degrees(np.sqrt(max(0.0, np.trace(cov[:3, :3])))))
    return pos, rot
