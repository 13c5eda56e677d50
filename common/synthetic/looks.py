"""Named studio looks of the synthetic walker, and the tuning / evaluation split.

A look is what a person brings to the studio and how it is lit: the garment style of each
material (``texture.GARMENT_STYLES``), sleeves and trouser length, hair, cloth folds, soft
or hard and specular light, the screen's unevenness, wrinkles and blue spill. Each look is
a set of ``SceneOptions`` overrides; the walker's seed then picks the colors within each
style, so one look with several seeds is several people. ``camouflage`` is the original
procedural texture, kept as one look of several.

Stereo presets are tuned on ``TUNING_LOOKS`` x ``TUNING_SEEDS``; benches report
``EVAL_LOOKS`` x ``EVAL_SEEDS``, which tuning never sees. The two look sets are disjoint
and each covers plain cloth, stripes or checks, denim, skin and hair under soft and under
specular light, so an evaluation look is new but not of a new kind. Look names are short
snake_case identifiers: the stereo bench names its datasets ``walk720_<look>`` and
``walk256_<look>``.

API::

    LOOKS: dict[str, Look]            every named look (name -> Look)
    TUNING_LOOKS, EVAL_LOOKS          tuple[str, ...], disjoint
    TUNING_SEEDS, EVAL_SEEDS          tuple[int, ...], disjoint walker seeds
    look_options(name, base=None)     -> SceneOptions of that look (ConfigError if unknown)
    check_look(name)                  -> name, or ConfigError naming the known looks

``common.synthetic.groundtruth.stereo_sample(..., look=NAME)`` renders a look through the DV camera
model (``dvcamera``) by default; ``synthetic://FACE/SIDE?look=NAME&camera=dv`` does the
same for the live synthetic cameras.
"""

from __future__ import annotations

import difflib
from collections.abc import Mapping
from dataclasses import dataclass, field

from common.errors import ConfigError
from common.synthetic.walker import SceneOptions, options_replace

#: a soft studio: wrapped diffuse light, more ambient, soft shadow edges
_SOFT: dict[str, object] = {"light_wrap": 0.45, "ambient": 0.38, "key_light": 0.5,
                            "fill_light": 0.3, "shadow_softness_deg": 6.0,
                            "shadow_strength": 0.25}
#: a hard key from high on one side, with highlights on skin
_HARD: dict[str, object] = {"light_wrap": 0.0, "ambient": 0.28, "key_light": 0.7,
                            "fill_light": 0.18, "key_light_dir": (0.55, 0.8, 0.3),
                            "shadow_strength": 0.4, "skin_specular": 0.18}
#: a cloth screen as a real studio hangs it
_SCREEN: dict[str, object] = {"screen_unevenness": 0.08, "screen_wrinkles": 0.35,
                              "screen_spill": 0.1}


@dataclass(frozen=True)
class Look:
    """One named look: a description and the ``SceneOptions`` fields it sets."""

    name: str
    description: str
    options: Mapping[str, object] = field(default_factory=dict)


def _look(name: str, description: str, *groups: Mapping[str, object],
          **options: object) -> Look:
    merged: dict[str, object] = {}
    for g in groups:
        merged.update(g)
    merged.update(options)
    return Look(name=name, description=description, options=merged)


LOOKS: dict[str, Look] = {look.name: look for look in (
    _look("camouflage", "the original procedural camouflage texture on every material, "
          "hard light, smooth screen (SceneOptions defaults)"),
    # -- tuning
    _look("tee_jeans", "plain cotton tee with folds, washed jeans, short hair; soft light",
          _SOFT, _SCREEN, shirt_style="plain", trousers_style="denim", skin_style="skin",
          shoes_style="plain", hair="short", folds=0.8),
    _look("pinstripe_suit", "pinstriped suit, long sleeves, short hair; hard specular light",
          _HARD, _SCREEN, shirt_style="pinstripe", trousers_style="pinstripe",
          skin_style="skin", shoes_style="plain", sleeves="long", hair="short", folds=0.5,
          specular=0.08, shininess=30.0),
    _look("flannel_check", "checked flannel shirt, long sleeves, jeans, long hair; soft "
          "light, strong spill", _SOFT, _SCREEN, shirt_style="check", trousers_style="denim",
          skin_style="skin", shoes_style="plain", sleeves="long", hair="long", folds=0.7,
          screen_spill=0.15),
    _look("tank_top", "sleeveless plain top, plain trousers, long hair, shiny skin; hard "
          "light", _HARD, _SCREEN, shirt_style="plain", trousers_style="plain",
          skin_style="skin", shoes_style="plain", sleeves="none", hair="long", folds=0.6,
          skin_specular=0.28),
    # -- evaluation
    _look("polo_chinos", "plain polo shirt, plain chinos, short hair; hard specular light",
          _HARD, _SCREEN, shirt_style="plain", trousers_style="plain", skin_style="skin",
          shoes_style="plain", hair="short", folds=0.9, screen_wrinkles=0.5),
    _look("breton_stripes", "striped long-sleeved top, jeans, long hair; soft light",
          _SOFT, _SCREEN, shirt_style="stripes", trousers_style="denim", skin_style="skin",
          shoes_style="plain", sleeves="long", hair="long", folds=0.6),
    _look("double_denim", "denim shirt, jeans, short hair; hard light, uneven screen",
          _HARD, _SCREEN, shirt_style="denim", trousers_style="denim", skin_style="skin",
          shoes_style="plain", sleeves="long", hair="short", folds=0.7,
          screen_unevenness=0.12),
    _look("check_shorts", "checked short-sleeved shirt, plain shorts, bare shins, short "
          "hair; soft light", _SOFT, _SCREEN, shirt_style="check", trousers_style="plain",
          skin_style="skin", shoes_style="plain", legs="shorts", hair="short", folds=0.8),
)}

TUNING_LOOKS: tuple[str, ...] = ("camouflage", "tee_jeans", "pinstripe_suit", "flannel_check",
                                 "tank_top")
EVAL_LOOKS: tuple[str, ...] = ("polo_chinos", "breton_stripes", "double_denim", "check_shorts")
#: walker seeds (colors, noise, camera gains); scene files use seed 0, a tuning seed
TUNING_SEEDS: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6, 7)
EVAL_SEEDS: tuple[int, ...] = (1001, 1002, 1003, 1004, 1005, 1006, 1007, 1008)


def check_look(name: str, key: str = "look") -> str:
    """``name`` if it is a known look, else a ConfigError naming the closest and all."""
    if name not in LOOKS:
        close = difflib.get_close_matches(name, list(LOOKS), n=1)
        hint = (f"did you mean '{close[0]}'? " if close else "") + \
            "looks: " + ", ".join(LOOKS)
        raise ConfigError(f"unknown look '{name}'", key=key, hint=hint)
    return name


def look_options(name: str, base: SceneOptions | None = None) -> SceneOptions:
    """The ``SceneOptions`` of look ``name``: ``base`` (default: the defaults) with the
    look's fields set."""
    look = LOOKS[check_look(name)]
    return options_replace(base if base is not None else SceneOptions(), **look.options)
