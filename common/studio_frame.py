"""The studio frame: where world coordinates come from, as a crew sets them with the board.

Every pair's pose (``world_from_left`` in its calibration) is in one studio frame, the one
the scene's box is written in: world y up, +z towards the front pair, +x towards the right
pair, metres. A crew fixes it by standing the calibration board at the origin placement:
upright on a stand that turns in quarter turns, the printed pattern's centre at the box
centre, the print facing halfway between the front and the right pair (45 degrees from
each), held still, then turned a quarter turn to face between the right and back pairs,
and so on round (``placement_order``). Each still placement is a board pose known exactly
in the studio frame; ``relief calibrate studio`` takes them as the frame's definition, and
the synthetic board stands its board there, so both sides share one definition. Several
placements average out what one view of a far board gets wrong.

Board coordinates are OpenCV's: origin at the printed pattern's top-left corner, x along
its rows, y down its columns, z into the board (away from whoever reads the print); a
pose maps board metres to world metres, ``X_w = R @ X_b + t``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from common.camera import PinholeCamera
from common.errors import ConfigError
from common.geometry import simple_rig_cameras
from common.scene import FACE_DEFAULT_ANGLES_DEG, BoxConfig, SceneConfig, SimpleRig

F64 = NDArray[np.float64]

#: the origin placement's diagonals by preference: the board faces halfway between two
#: neighbouring sides of the box, so both pairs there see it at 45 degrees (a board seen
#: square on gives its tilt poorly: a 0.1 degree error is 6 mm at 3.5 m)
DIAGONALS: tuple[tuple[str, str], ...] = (("front", "right"), ("right", "back"),
                                          ("back", "left"), ("left", "front"))
#: facing, per diagonal and for a scene with only a top pair (the board leant back 45 deg)
_FACING: dict[tuple[str, ...], tuple[float, float, float]] = {
    ("front", "right"): (1.0, 0.0, 1.0), ("right", "back"): (1.0, 0.0, -1.0),
    ("back", "left"): (-1.0, 0.0, -1.0), ("left", "front"): (-1.0, 0.0, 1.0),
    ("top",): (0.0, 1.0, 1.0)}


@dataclass(frozen=True)
class BoardPose:
    """Where the board is: ``X_w = R @ X_b + t`` (board metres to world metres)."""

    R: F64
    t: F64

    def centre_m(self, size_m: tuple[float, float]) -> F64:
        """World position of the pattern's centre for a pattern ``size_m`` (w, h) metres."""
        return self.R @ np.array([size_m[0] / 2, size_m[1] / 2, 0.0]) + self.t

    @property
    def normal(self) -> F64:
        """Unit world direction the printed side faces (board -z)."""
        return -self.R[:, 2]

    @classmethod
    def centred(cls, centre_m: F64, R: F64, size_m: tuple[float, float]) -> BoardPose:
        """The pose with axes ``R`` whose pattern centre is at ``centre_m``."""
        return cls(R=R, t=np.asarray(centre_m, float)
                   - R @ np.array([size_m[0] / 2, size_m[1] / 2, 0.0]))


def board_axes(facing: F64, up: F64) -> F64:
    """Board axes (columns x, y, z in world) of a print facing ``facing`` with its top edge
    towards ``up`` (``up`` projected onto the board plane; world -z if it is the normal)."""
    z_b = -np.asarray(facing, float) / np.linalg.norm(facing)
    up_in = np.asarray(up, float) - (np.asarray(up, float) @ z_b) * z_b
    if np.linalg.norm(up_in) < 1e-6:
        alt = np.array([0.0, 0.0, -1.0])
        up_in = alt - (alt @ z_b) * z_b
    y_b = -up_in / np.linalg.norm(up_in)
    x_b = np.cross(y_b, z_b)
    return np.column_stack([x_b, y_b, z_b])


def origin_placements(faces: Sequence[str]) -> tuple[tuple[str, ...], ...]:
    """The origin placements for the scene's pairs, in the order a crew makes them: the
    board on a stand that turns in quarter turns about the box centre's vertical, facing
    each diagonal that has a pair of the scene on it in turn (front-right, right-back,
    back-left, left-front); for a top pair alone, the board leant back facing the front."""
    out = tuple(d for d in DIAGONALS if any(f in faces for f in d))
    if out:
        return out
    if "top" in faces:
        return (("top",),)
    raise ConfigError("the scene has no camera pair to define the studio origin", key="pairs")


def origin_diagonal(faces: Sequence[str]) -> tuple[str, ...]:
    """The first placement: the first diagonal with both of its pairs in the scene, else
    the first with one of them (``origin_placements``' first turn then starts there)."""
    placements = origin_placements(faces)
    for diagonal in placements:
        if all(f in faces for f in diagonal):
            return diagonal
    return placements[0]


def placement_order(faces: Sequence[str]) -> tuple[tuple[str, ...], ...]:
    """``origin_placements`` starting at ``origin_diagonal`` (the quarter turns go on from
    there)."""
    placements = origin_placements(faces)
    k = placements.index(origin_diagonal(faces))
    return placements[k:] + placements[:k]


def origin_board_pose(diagonal: Sequence[str], box: BoxConfig,
                      size_m: tuple[float, float]) -> BoardPose:
    """Where the origin placement facing ``diagonal`` puts a pattern of ``size_m`` (w, h)
    metres: its centre at the box centre, upright (top edge up), the print facing halfway
    between the diagonal's two sides of the box, e.g. between +z (front) and +x (right);
    for ``("top",)``, facing the front and leant back 45 degrees."""
    facing = np.asarray(_FACING[tuple(diagonal)], float)
    R = board_axes(facing, np.array([0.0, 1.0, 0.0]))
    return BoardPose.centred(np.asarray(box.centre_m, float), R, size_m)


def nominal_cameras(scene: SceneConfig) -> dict[str, tuple[PinholeCamera, PinholeCamera]]:
    """Every pair's cameras where the scene file places them, at the scene's frame size:
    its simple ``rig``, or for a pair that names a calibration file instead (which the
    studio calibration may be about to write) the default rig of its face."""
    out = {}
    for pair in scene.pairs:
        rig = pair.rig
        if rig is None:
            az, el = FACE_DEFAULT_ANGLES_DEG[pair.face]
            rig = SimpleRig(azimuth_deg=az, elevation_deg=el)
        out[pair.face] = simple_rig_cameras(rig, scene.box, scene.frames.width,
                                            scene.frames.height)
    return out
