"""Synthetic ground truth: a seeded, textured, articulated figure walking in a blue studio.

The thesis tuned its matcher on scenes rendered with exact depth; this package does the
same in code. ``WalkerScene.render(camera, time_s)`` ray-casts the figure through any
pinhole camera and returns exact color, depth, silhouette and surface points
(``SynthView``); ``HARD_CASES`` names the numerically hard situations of DESIGN.md, of
which ``RENDER_CASES`` come from the renderer and ``IMAGE_CASES`` from
``apply_image_case`` applied to a rendered pair.
"""

from common.synthetic.figure import PART_NAMES, BodyPart, WalkPath
from common.synthetic.hardcases import HARD_CASES, IMAGE_CASES, RENDER_CASES, apply_image_case
from common.synthetic.walker import SceneOptions, SynthView, WalkerScene, options_replace

__all__ = [
    "HARD_CASES", "IMAGE_CASES", "PART_NAMES", "RENDER_CASES", "BodyPart", "SceneOptions",
    "SynthView", "WalkPath", "WalkerScene", "apply_image_case", "options_replace",
]
