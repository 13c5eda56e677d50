"""Stereo bench datasets: the walker looks (walk720_/walk256_), the realtex pairs and the
hard cases as frames with truth, the split, the valid pixels.
"""


from __future__ import annotations

import importlib
import inspect
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.errors import ConfigError

SCENE_DEFAULT = "common/scenes/four_pairs.toml"
SPLITS = ("tune", "eval")
#: walker seeds while common.synthetic.looks (named looks with their own seeds) is absent;
#: the same numbers as its TUNING_SEEDS / EVAL_SEEDS begin with
FALLBACK_WALK_SEEDS = {"tune": (0, 1), "eval": (1001, 1002)}
#: dataset groups a run holds by default, in order
GROUPS = ("walk720", "walk256", "realtex", "hard")
#: groups a run holds when ``--datasets`` names them: ``frame720``, the walker's whole
#: 720x576 frames matched as ``relief depth`` would (no silhouette, a wide range)
OPTIONAL_GROUPS = ("frame720",)
#: every group of the summary and the plot, in order
ALL_GROUPS = GROUPS + OPTIONAL_GROUPS
#: disparities a whole walker frame searches beyond the box's range on each side (a user's
#: range for the whole frame, not the scene's tight one)
WHOLE_FRAME_MARGIN_PX = 16

F32 = NDArray[np.float32]
BoolArray = NDArray[np.bool_]


@dataclass
class Frame:
    """One scored stereo frame. ``valid``: pixels with a usable truth (non-occluded);
    ``valid_all``: the same with occluded pixels included (realtex only)."""

    left: NDArray[Any]
    right: NDArray[Any]
    gt: F32
    valid: BoolArray
    silhouette: BoolArray | None
    dmin: int
    dmax: int
    rig: Any = None
    valid_all: BoolArray | None = None


# ---------------------------------------------------------------------------- datasets
def _scene_path(arg: str | None) -> Path:
    if arg:
        return Path(arg)
    return Path(__file__).resolve().parents[3] / SCENE_DEFAULT


def looks_module() -> Any | None:
    """common.synthetic.looks (named walker looks and their split) when it is built and
    ``stereo_sample`` takes ``look=``; None until then."""
    try:
        mod = importlib.import_module("common.synthetic.looks")
    except ModuleNotFoundError:
        return None
    from common.synthetic.groundtruth import stereo_sample
    if "look" not in inspect.signature(stereo_sample).parameters:
        return None
    return mod


def walk_split(split: str) -> tuple[tuple[str, ...], tuple[int, ...], bool]:
    """(looks, seeds, looks_known) of a split; without the looks module the one look the
    walker has is called ``default`` and only the seeds differ between splits."""
    if split not in SPLITS:
        raise ConfigError(f"unknown split {split!r}", key="--split", hint="use tune or eval")
    mod = looks_module()
    if mod is None:
        return ("default",), FALLBACK_WALK_SEEDS[split], False
    if split == "tune":
        return tuple(mod.TUNING_LOOKS), tuple(mod.TUNING_SEEDS), True
    return tuple(mod.EVAL_LOOKS), tuple(mod.EVAL_SEEDS), True


def walking_frames(scene: Any, pair: str, size: tuple[int, int], n: int,
                   hard_case: str | None = None, *, seed: int = 0, look: str | None = None,
                   camera: str | None = None, times: Sequence[float] | None = None
                   ) -> Iterator[Frame]:
    """``n`` frames of the walker through ``pair`` (times spread over the walk); ``look`` /
    ``camera`` go to stereo_sample when given (its defaults otherwise: a named look is seen
    through the interlaced DV camera)."""
    from common.synthetic.groundtruth import stereo_sample
    ts = list(times) if times is not None else [0.2 + 1.6 * k / max(1, n) for k in range(n)]
    for t in ts:
        kw: dict[str, Any] = {k: v for k, v in (("look", look), ("camera", camera))
                              if v is not None}
        s = stereo_sample(scene, pair, t, size=size, hard_case=hard_case, seed=seed, **kw)
        yield _sample_frame(s)


def _sample_frame(s: Any) -> Frame:
    if s.left.shape[:2] != s.disparity_gt.shape:
        # an image-level case that resizes the images has no matching truth: run the
        # matchers (they must not crash) but score nothing
        shape = s.left.shape[:2]
        return Frame(s.left, s.right, np.full(shape, np.nan, np.float32),
                     np.zeros(shape, bool), None, s.min_disparity, s.max_disparity)
    return Frame(s.left, s.right, s.disparity_gt, s.valid, s.silhouette, s.min_disparity,
                 s.max_disparity, s.rig)


def look_frames(scene: Any, size: tuple[int, int], n: int, look: str | None,
                seeds: Sequence[int], camera: str | None = None) -> list[Frame]:
    """``n`` frames of one look: the scene's pairs and the split's seeds in turn, each at
    its own instant of the walk."""
    pairs = [p.face for p in scene.pairs]
    out = []
    for k in range(n):
        t = 0.2 + 1.6 * (k + 0.5) / max(1, n)
        seed = seeds[(k // len(pairs)) % len(seeds)]     # every pair meets every seed
        out += list(walking_frames(scene, pairs[k % len(pairs)], size, 1, seed=seed,
                                   look=look, camera=camera, times=[t]))
    return out


def whole_frames(frames: Sequence[Frame], margin_px: int = WHOLE_FRAME_MARGIN_PX
                 ) -> list[Frame]:
    """The walker's frames as whole frames: no silhouette for the matchers, the range widened
    by ``margin_px`` each side; still scored on the person's pixels (where the truth is)."""
    return [Frame(f.left, f.right, f.gt, f.valid, None, f.dmin - margin_px, f.dmax + margin_px,
                  f.rig) for f in frames]


def realtex_frames(split: str, size: tuple[int, int], n: int | None) -> list[tuple[str, Frame]]:
    from common.synthetic.realtex import realtex_pairs
    return [(p.name, Frame(p.left, p.right, p.disparity_gt, p.valid, None, p.min_disparity,
                           p.max_disparity, valid_all=np.isfinite(p.disparity_gt)))
            for p in realtex_pairs(split, size, n=n)]
