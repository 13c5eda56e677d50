"""``synthetic://PAIR/SIDE?board=charuco``: a synthetic camera that sees the calibration walk.

The studio calibration's source for the synthetic studio: instead of the walker, each
frame shows the printed board where the crew's scripted walk (common.synthetic.board) holds
it at that trigger index, through the pair's *true* camera (the scene's nominal rig moved
by a few cm and degrees, seeded, so the answer is not the scene file). Every camera of
every pair follows the same walk, so frames with the same trigger index show the same
instant. The walk ends after its last pose (SourceEnded). URI parameters:

- ``board``: ``charuco`` or ``chessboard``; ``squares`` (``8x6``), ``square_mm``,
  ``marker_mm``, ``dictionary``: the printed board (default: the studio board,
  ``capture_client.calibrate.STUDIO_BOARD``);
- ``rig_seed`` (default: the scene's seed) and ``perturb`` (default 1; 0 puts the cameras
  exactly where the scene says): the true cameras;
- ``defocus_px`` (0.6) and ``noise_dn`` (1.5): a sharper or poorer camera;
- ``per_pair``, ``per_link``, ``origin_frames``: the walk's length (ScriptPlan).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from capture_client.calibrate import STUDIO_BOARD, BoardSpec
from capture_client.sources.base import Pacer, SourceConfig, SourceUri, ThreadedFrameSource
from common.camera import PinholeCamera
from common.errors import ConfigError, SourceEnded
from common.scene import SceneConfig
from common.studio_frame import BoardPose, nominal_cameras
from common.synthetic.board import (
    ScriptPlan,
    render_board_view,
    studio_script,
    studio_truth,
)

if TYPE_CHECKING:
    from capture_client.sync import TriggerTickListener

log = logging.getLogger(__name__)

#: the URI parameters a board source reads
BOARD_PARAMS = {"board", "squares", "square_mm", "marker_mm", "dictionary", "rig_seed",
                "perturb", "defocus_px", "noise_dn", "per_pair", "per_link", "origin_frames"}
#: print resolution the board is rendered from
PRINT_PX_PER_SQUARE = 60


def board_from_uri(u: SourceUri) -> BoardSpec:
    """The printed board a board URI names (the studio board where it names nothing)."""
    base = STUDIO_BOARD
    squares = u.params.get("squares")
    sx, sy = base.squares_x, base.squares_y
    if squares is not None:
        try:
            sx, sy = (int(v) for v in squares.lower().split("x"))
        except ValueError:
            raise ConfigError(f"source URI '{u.text}': squares must look like 8x6, got "
                              f"'{squares}'", key="source") from None
    mm = 1000.0
    return BoardSpec(kind=u.params.get("board") or base.kind, squares_x=sx, squares_y=sy,
                     square_m=(u.get_float("square_mm", base.square_m * mm) or 0.0) / mm,
                     marker_m=(u.get_float("marker_mm", base.marker_m * mm) or 0.0) / mm,
                     dictionary=u.params.get("dictionary", base.dictionary))


@dataclass(frozen=True)
class BoardWalk:
    """One studio's calibration walk as one camera sees it: the print, the true camera and
    the board pose at every trigger index."""

    board: BoardSpec
    camera: PinholeCamera
    poses: tuple[BoardPose, ...]
    seed: int
    defocus_px: float = 0.6
    noise_dn: float = 1.5

    @cached_property
    def _print(self) -> tuple[NDArray[np.uint8], int]:
        return self.board.print_image(PRINT_PX_PER_SQUARE)

    def frame(self, index: int, salt: int) -> NDArray[np.uint8]:
        """The camera's BGR frame (H, W, 3) uint8 at trigger ``index``."""
        image, margin = self._print
        return render_board_view(self.camera, image, self.board.pattern_m, margin,
                                 self.poses[index], seed=self.seed,
                                 frame_key=index * 2 + salt, defocus_px=self.defocus_px,
                                 noise_dn=self.noise_dn)


def board_walk(scene: SceneConfig, face: str, side: str, u: SourceUri) -> BoardWalk:
    """The walk a board URI of pair ``face``, camera ``side`` sees (module docstring)."""
    board = board_from_uri(u)
    seed = u.get_int("rig_seed", scene.seed) or 0
    nominal = nominal_cameras(scene)
    if face not in nominal:
        raise ConfigError(f"synthetic source '{u.text}' names pair '{face}', which the scene "
                          f"does not have", key="source")
    truth = studio_truth(nominal, seed, perturb=u.get_bool("perturb", True))
    default = ScriptPlan()
    plan = ScriptPlan(origin_frames=u.get_int("origin_frames", default.origin_frames) or 0,
                      per_pair=u.get_int("per_pair", default.per_pair) or 0,
                      per_link=u.get_int("per_link", default.per_link) or 0)
    poses = studio_script(scene.box, nominal, board.pattern_m, seed, plan=plan)
    return BoardWalk(board=board, camera=truth[face][0 if side == "left" else 1],
                     poses=tuple(poses), seed=seed,
                     defocus_px=u.get_float("defocus_px", 0.6) or 0.0,
                     noise_dn=u.get_float("noise_dn", 1.5) or 0.0)


class SyntheticBoardSource(ThreadedFrameSource):
    """One camera of a synthetic pair during the calibration walk (module docstring)."""

    trust_monotonic_timestamps = True

    def __init__(self, config: SourceConfig, walk: BoardWalk, side: str, *,
                 trigger: TriggerTickListener | None = None) -> None:
        super().__init__(config, backpressure=not config.pace)
        self.walk = walk
        self.side = side
        self._index = 0
        self._last_tick = -1
        self._trigger = trigger
        self._pacer = Pacer(config.fps if config.pace else None)

    @classmethod
    def from_uri(cls, uri: str, scene: SceneConfig, *, pace: bool = True,
                 trigger: TriggerTickListener | None = None) -> SyntheticBoardSource:
        """``synthetic://FACE/SIDE?board=...`` of ``scene``; ``pace`` False delivers frames
        as fast as they are taken (nothing dropped)."""
        u = SourceUri.parse(uri)
        u.check_params(BOARD_PARAMS)
        face, _, side = u.location.strip("/").partition("/")
        side = side or "left"
        if side not in ("left", "right"):
            raise ConfigError(f"synthetic source side must be 'left' or 'right', got '{side}'",
                              key="source")
        return cls(SourceConfig(name=f"{face}.{side}", fps=scene.frames.fps, pace=pace),
                   board_walk(scene, face, side, u), side, trigger=trigger)

    @property
    def frames_total(self) -> int:
        return len(self.walk.poses)

    def read_frame(self) -> tuple[NDArray[np.uint8], int | None, int | None]:
        salt = 0 if self.side == "left" else 1
        if self._trigger is not None:
            tick = self._trigger.next_tick(self._last_tick, self._stop_event, self.name)
            self._last_tick = tick.index
            if tick.index >= self.frames_total:
                raise SourceEnded(f"source '{self.name}': the calibration walk is over")
            return self.walk.frame(tick.index, salt), tick.local_ns, tick.index
        if self._index >= self.frames_total:
            raise SourceEnded(f"source '{self.name}': the calibration walk is over")
        due = self._pacer.wait(self._index, self._stop_event)
        index = self._index
        self._index += 1
        return self.walk.frame(index, salt), due, index
