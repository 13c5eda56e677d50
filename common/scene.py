"""Scene model: the TOML file that describes one production, loaded into frozen dataclasses.

A scene says exactly what a production needs and nothing more: the bounding box the person
stays in, the blue-screen key color, frame size and rate, the trigger mode, the server's
address, and the camera pairs present (1-5, one per box face), each with its two source URIs
and its calibration — either a calibration file (``relief calibrate`` writes it) or the
thesis' simple rig (distance, azimuth, elevation, verge angle). Unknown or wrong-typed keys
are rejected with the file, the key and a hint; every component gets its own frozen config.

Example (see deploy/scenes/)::

    [box]
    centre_m = [0.0, 1.0, 0.0]
    size_m = [1.2, 2.0, 1.2]

    [frames]
    width = 720
    height = 576
    fps = 25

    [pairs.front]
    left = "synthetic://front/left"
    right = "synthetic://front/right"
    rig = { distance_m = 3.5, azimuth_deg = 0, elevation_deg = 0, verge_deg = 6, fov_deg = 50 }
"""

from __future__ import annotations

import difflib
import hashlib
import json
import numbers
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

from common.config_table import ConfigTable
from common.errors import ConfigError

FACES: tuple[str, ...] = ("front", "right", "back", "left", "top")
#: outward unit normal of each box face (world y up; 'front' faces +z)
FACE_NORMALS: dict[str, tuple[float, float, float]] = {
    "front": (0.0, 0.0, 1.0), "right": (1.0, 0.0, 0.0), "back": (0.0, 0.0, -1.0),
    "left": (-1.0, 0.0, 0.0), "top": (0.0, 1.0, 0.0),
}
#: default simple-rig placement of each face's pair
FACE_DEFAULT_ANGLES_DEG: dict[str, tuple[float, float]] = {
    "front": (0.0, 0.0), "right": (90.0, 0.0), "back": (180.0, 0.0), "left": (270.0, 0.0),
    "top": (0.0, 90.0),
}
TRIGGER_MODES: tuple[str, ...] = ("hardware", "software", "free")
SECURITY_MODES: tuple[str, ...] = ("plain", "curve")


@dataclass(frozen=True)
class BoxConfig:
    """The bounding box the object stays inside (world metres, y up)."""

    centre_m: tuple[float, float, float] = (0.0, 1.0, 0.0)
    size_m: tuple[float, float, float] = (1.2, 2.0, 1.2)

    @property
    def half_m(self) -> tuple[float, float, float]:
        return (self.size_m[0] / 2, self.size_m[1] / 2, self.size_m[2] / 2)


@dataclass(frozen=True)
class MatteConfig:
    """The blue-screen key: the scene's ``[background]`` settings, by the same names, as
    ``capture_client.matting`` uses them (HSV: hue in degrees, saturation and value 0-255).

    key: the background color (B, G, R), or 'auto' (median of the first frame's border, or
    the whole frame, over its saturated pixels). A pixel is background when its hue is
    within ``hue_band_deg`` of the key's, S >= max(min_saturation, sat_min_frac * S_key) and
    V >= max(min_value, value_min_frac * V_key). The rest tune the clean-up (specks, holes,
    morphology, despill, edge coverage) and rarely need setting.
    """

    key: tuple[int, int, int] | Literal["auto"] = "auto"
    auto_region: Literal["border", "frame"] = "border"
    border_frac: float = 0.08
    hue_band_deg: float = 24.0
    sat_min_frac: float = 0.4
    min_saturation: int = 60
    value_min_frac: float = 0.22
    min_value: int = 30
    speck_area_px: int = 16
    hole_area_px: int = 64
    open_px: int = 0
    close_px: int = 0
    despill_px: int = 2
    edge_chroma_dist: float = 0.07
    edge_coverage: bool = True

    def __post_init__(self) -> None:
        if self.key != "auto":
            key = self.key
            if (not isinstance(key, tuple | list) or len(key) != 3
                    or not all(isinstance(c, numbers.Integral) and 0 <= int(c) <= 255
                               for c in key)):
                raise ConfigError(f"must be 'auto' or three integers 0-255 (B, G, R), got "
                                  f"{key!r}", key="key")
        if self.auto_region not in ("border", "frame"):
            raise ConfigError(f"must be 'border' or 'frame', got {self.auto_region!r}",
                              key="auto_region")
        if not 0.0 < self.border_frac <= 0.5:
            raise ConfigError(f"must be in (0, 0.5], got {self.border_frac!r}", key="border_frac")
        if not 0.0 < self.hue_band_deg <= 180.0:
            raise ConfigError(f"must be in (0, 180] degrees, got {self.hue_band_deg!r}",
                              key="hue_band_deg")
        if not 0.0 <= self.edge_chroma_dist <= 1.0:
            raise ConfigError(f"must be in [0, 1] (0 disables), got {self.edge_chroma_dist!r}",
                              key="edge_chroma_dist")
        for name in ("sat_min_frac", "value_min_frac"):
            if not 0.0 <= float(getattr(self, name)) <= 1.0:
                raise ConfigError(f"must be in [0, 1], got {getattr(self, name)!r}", key=name)
        for name in ("min_saturation", "min_value"):
            if not 0 <= int(getattr(self, name)) <= 255:
                raise ConfigError(f"must be in 0-255, got {getattr(self, name)!r}", key=name)
        for name in ("speck_area_px", "hole_area_px", "open_px", "close_px", "despill_px"):
            if int(getattr(self, name)) < 0:
                raise ConfigError(f"must be >= 0, got {getattr(self, name)!r}", key=name)


@dataclass(frozen=True)
class BackgroundConfig:
    """The ``[background]`` table: the blue-screen key the clients' matte uses (``matte``,
    one :class:`MatteConfig` from this file to the matting stage) and the plate the render
    server shows instead of the screen."""

    matte: MatteConfig = field(default_factory=lambda: MatteConfig())
    plate_bgr: tuple[int, int, int] = (40, 40, 40)
    #: an image that replaces the blue screen in the rendered view (else plate_bgr)
    plate_image: Path | None = None


@dataclass(frozen=True)
class FramesConfig:
    width: int = 720
    height: int = 576
    fps: float = 25.0


@dataclass(frozen=True)
class TriggerConfig:
    mode: str = "software"
    slop_ms: float = 10.0


@dataclass(frozen=True)
class ServerConfig:
    """Where the render server binds (clients connect there; only this address is configured)."""

    address: str = "tcp://127.0.0.1:5555"
    trigger_address: str = "tcp://127.0.0.1:5556"
    #: "curve" (the default; needs keys_dir) or "plain", which must be written out; a scene
    #: that writes neither security nor keys_dir runs unencrypted on loopback only
    #: (``common.protocol.security``)
    security: str = "curve"
    swap_deadline_ms: float = 60.0
    #: a frame set older than this (since capture) when the renderer reaches it is skipped
    #: if a newer one waits: after a host stall the view catches up this far, not further
    catch_up_ms: float = 100.0
    #: folder of CURVE keys (``relief keys``); required when security = "curve"
    keys_dir: Path | None = None
    #: whether the scene wrote ``security`` (else it is the default)
    security_explicit: bool = False


@dataclass(frozen=True)
class SimpleRig:
    """The thesis' verged rig: both cameras look at the box centre from distance r; the right
    camera is the left one rotated by the verge angle about the centre (dz = r(1 - cos theta),
    dx = r sin theta). Azimuth 0 is the +z side, 90 the +x side; elevation up is positive."""

    distance_m: float = 3.5
    azimuth_deg: float = 0.0
    elevation_deg: float = 0.0
    verge_deg: float = 6.0
    fov_deg: float = 50.0


@dataclass(frozen=True)
class PairConfig:
    """One camera pair: the face it looks at, its two sources and its calibration."""

    face: str
    left: str
    right: str
    rig: SimpleRig | None = None
    calibration: Path | None = None
    stereo_preset: str = "default"


@dataclass(frozen=True)
class SceneConfig:
    name: str
    box: BoxConfig
    background: BackgroundConfig
    frames: FramesConfig
    trigger: TriggerConfig
    server: ServerConfig
    pairs: tuple[PairConfig, ...]
    source_path: Path | None = None
    seed: int = 0
    #: the ``[input]`` table (wheel / joystick / orbit / scripted path), validated by
    #: render_server.input when the server starts
    input: Mapping[str, Any] = field(default_factory=dict)

    def pair(self, face: str) -> PairConfig:
        for p in self.pairs:
            if p.face == face:
                return p
        names = ", ".join(p.face for p in self.pairs)
        raise ConfigError(f"no camera pair '{face}' in this scene (it has: {names})",
                          file=str(self.source_path) if self.source_path else None, key="pairs")

    @property
    def scene_id(self) -> str:
        """A short stable hash of what defines the geometry (box, frames, rigs)."""
        blob = json.dumps({"box": [self.box.centre_m, self.box.size_m],
                           "frames": [self.frames.width, self.frames.height],
                           "pairs": [[p.face, repr(p.rig), str(p.calibration)]
                                     for p in self.pairs]}, sort_keys=True)
        return hashlib.sha1(blob.encode()).hexdigest()[:12]


# --------------------------------------------------------------------------- validation

def _choice(value: str, choices: tuple[str, ...], file: str | None, key: str) -> str:
    if value not in choices:
        raise ConfigError(f"must be one of {', '.join(choices)}, got '{value}'", file=file,
                          key=key)
    return value


def _positive(value: float, file: str | None, key: str) -> float:
    if not value > 0:
        raise ConfigError(f"must be positive, got {value}", file=file, key=key)
    return value


def _rig(sec: ConfigTable, face: str) -> SimpleRig:
    az0, el0 = FACE_DEFAULT_ANGLES_DEG[face]
    rig = SimpleRig(
        distance_m=_positive(sec.get("distance_m", float, 3.5), sec.file, sec.key("distance_m")),
        azimuth_deg=sec.get("azimuth_deg", float, az0),
        elevation_deg=sec.get("elevation_deg", float, el0),
        verge_deg=sec.get("verge_deg", float, 6.0),
        fov_deg=sec.get("fov_deg", float, 50.0),
    )
    if not 0.5 <= abs(rig.verge_deg) <= 45:
        raise ConfigError(f"verge angle {rig.verge_deg} deg is outside 0.5..45 deg", file=sec.file,
                          key=sec.key("verge_deg"), hint="the thesis rig uses 6 deg")
    if not 5 <= rig.fov_deg <= 150:
        raise ConfigError(f"field of view {rig.fov_deg} deg is outside 5..150", file=sec.file,
                          key=sec.key("fov_deg"))
    if not -90 <= rig.elevation_deg <= 90:
        raise ConfigError("must be within -90..90 deg", file=sec.file,
                          key=sec.key("elevation_deg"))
    sec.finish()
    return rig


def _matte_config(sec: ConfigTable) -> MatteConfig:
    """The ``[background]`` table's key settings, each by its :class:`MatteConfig` name."""
    key_raw = sec.get("key", (str, list), "auto")
    if isinstance(key_raw, str):
        if key_raw != "auto":
            raise sec.error("key", f"must be 'auto' or [B, G, R], got '{key_raw}'")
        key: Literal["auto"] | tuple[int, int, int] = "auto"
    else:
        if len(key_raw) != 3 or not all(isinstance(v, int) and 0 <= v <= 255 for v in key_raw):
            raise sec.error("key", f"must be [B, G, R] integers 0-255, got {key_raw!r}")
        key = (key_raw[0], key_raw[1], key_raw[2])
    values: dict[str, Any] = {"key": key}
    for f in fields(MatteConfig):
        if f.name == "key" or not sec.has(f.name):
            continue
        default = getattr(MatteConfig, f.name)
        kind: Any = (int, float) if isinstance(default, float) else type(default)
        value = sec.get(f.name, kind)
        values[f.name] = float(value) if isinstance(default, float) else value
    try:
        return MatteConfig(**values)
    except ConfigError as exc:   # the range checks name the setting: add where it is
        name = exc.key or "key"
        raise sec.error(name, str(exc).split(": ", 1)[-1]) from None


def _keys_dir(raw: str | None, base_dir: Path | None) -> Path | None:
    if raw is None:
        return None
    path = Path(raw)
    return base_dir / path if not path.is_absolute() and base_dir is not None else path


def parse_scene(data: Mapping[str, Any], *, file: str | None = None,
                base_dir: Path | None = None) -> SceneConfig:
    """Validate a parsed TOML mapping into a :class:`SceneConfig` (raises ConfigError)."""
    root = ConfigTable(dict(data), "", file)
    name = root.get("name", str, Path(file).stem if file else "scene")
    seed = root.get("seed", int, 0)

    box_s = root.table("box")
    box = BoxConfig(centre_m=box_s.vector("centre_m", 3, (0.0, 1.0, 0.0)),  # type: ignore[arg-type]
                    size_m=box_s.vector("size_m", 3, (1.2, 2.0, 1.2), positive=True))  # type: ignore[arg-type]
    box_s.finish()

    bg_s = root.table("background")
    matte = _matte_config(bg_s)
    plate = bg_s.vector("plate_bgr", 3, (40, 40, 40))
    plate_image_raw = bg_s.get("plate_image", str, None)
    plate_image = None
    if plate_image_raw is not None:
        plate_image = Path(plate_image_raw)
        if not plate_image.is_absolute() and base_dir is not None:
            plate_image = base_dir / plate_image
    background = BackgroundConfig(
        matte=matte, plate_bgr=(int(plate[0]), int(plate[1]), int(plate[2])),
        plate_image=plate_image)
    bg_s.finish()

    fr_s = root.table("frames")
    frames = FramesConfig(width=fr_s.get("width", int, 720), height=fr_s.get("height", int, 576),
                          fps=_positive(fr_s.get("fps", float, 25.0), file, "frames.fps"))
    for k in ("width", "height"):
        v = getattr(frames, k)
        if not 16 <= v <= 8192:
            raise ConfigError(f"must be within 16..8192 px, got {v}", file=file, key=f"frames.{k}")
    fr_s.finish()

    tr_s = root.table("trigger")
    trigger = TriggerConfig(
        mode=_choice(tr_s.get("mode", str, "software"), TRIGGER_MODES, file, "trigger.mode"),
        slop_ms=_positive(tr_s.get("slop_ms", float, 10.0), file, "trigger.slop_ms"))
    tr_s.finish()

    sv_s = root.table("server")
    server = ServerConfig(
        address=sv_s.get("address", str, "tcp://127.0.0.1:5555"),
        trigger_address=sv_s.get("trigger_address", str, "tcp://127.0.0.1:5556"),
        security=_choice(sv_s.get("security", str, "curve"), SECURITY_MODES, file,
                         "server.security"),
        security_explicit=sv_s.has("security"),
        swap_deadline_ms=_positive(sv_s.get("swap_deadline_ms", float, 60.0), file,
                                   "server.swap_deadline_ms"),
        catch_up_ms=_positive(sv_s.get("catch_up_ms", float, 100.0), file,
                              "server.catch_up_ms"),
        keys_dir=_keys_dir(sv_s.get("keys_dir", str, None), base_dir))
    for k in ("address", "trigger_address"):
        if "://" not in getattr(server, k):
            raise ConfigError(f"must be a ZeroMQ endpoint like tcp://HOST:PORT, got "
                              f"'{getattr(server, k)}'", file=file, key=f"server.{k}")
    sv_s.finish()

    pairs_s = root.table("pairs")
    pairs: list[PairConfig] = []
    for face in pairs_s.data:
        where = f"pairs.{face}"
        if face not in FACES:
            close = difflib.get_close_matches(face, FACES, n=1)
            raise ConfigError("is not a box face", file=file, key=where,
                              hint=f"did you mean '{close[0]}'?" if close else
                              f"faces are {', '.join(FACES)}")
        p_s = pairs_s.table(face)
        left = p_s.get("left", str, required=True)
        right = p_s.get("right", str, required=True)
        for k, uri in (("left", left), ("right", right)):
            if "://" not in uri:
                raise ConfigError(f"must be a source URI like v4l2:///dev/video0, "
                                  f"dv1394://, iidc://GUID, file://PATH or synthetic://, "
                                  f"got '{uri}'", file=file, key=f"{where}.{k}")
        calib_raw = p_s.get("calibration", str, None)
        rig = None
        calibration = None
        if "rig" in p_s.data and calib_raw is not None:
            raise ConfigError("give either 'rig' or 'calibration', not both", file=file, key=where)
        if calib_raw is not None:
            calibration = Path(calib_raw)
            if not calibration.is_absolute() and base_dir is not None:
                calibration = base_dir / calibration
        else:
            rig = _rig(p_s.table("rig"), face)
        preset = p_s.get("stereo_preset", str, "default")
        p_s.finish()
        pairs.append(PairConfig(face=face, left=left, right=right, rig=rig,
                                calibration=calibration, stereo_preset=preset))
    if not 1 <= len(pairs) <= 5:
        raise ConfigError(f"a scene needs 1 to 5 camera pairs, found {len(pairs)}", file=file,
                          key="pairs", hint="add a [pairs.front] table with left/right sources")
    # [input] belongs to the render server's input layer, which validates it by name
    input_table = root.get("input", dict, {})
    root.finish()
    return SceneConfig(name=name, box=box, background=background, frames=frames, trigger=trigger,
                       server=server, pairs=tuple(pairs), source_path=Path(file) if file else None,
                       seed=seed, input=input_table)


def load_scene(path: str | Path) -> SceneConfig:
    """Load and validate a scene TOML file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError("scene file not found", file=str(p),
                          hint="examples are in deploy/scenes/") from None
    except OSError as exc:
        raise ConfigError(f"cannot read scene file: {exc.strerror}", file=str(p)) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not valid TOML: {exc}", file=str(p)) from None
    return parse_scene(data, file=str(p), base_dir=p.parent)


def default_scene_path() -> Path:
    """The scene `relief synth` / `relief demo` use when none is given (4 synthetic pairs)."""
    return Path(__file__).resolve().parent / "scenes" / "four_pairs.toml"


def check_live_trigger(scene: SceneConfig, face: str) -> None:
    """Before pair ``face`` streams live: refuse a trigger mode its cameras cannot share.

    Synthetic cameras have no trigger line: without the server's ticks (``mode =
    "software"``) each synthetic client numbers its frames from its own start, so in a
    scene of several pairs no two pairs' numbers meet and the server can hardly ever
    assemble a frame set. Recording alone (``relief record``) and one-pair scenes are fine."""
    pair = scene.pair(face)
    synthetic = all(uri.startswith("synthetic:") for uri in (pair.left, pair.right))
    if scene.trigger.mode == "software" or not synthetic or len(scene.pairs) < 2:
        return
    raise ConfigError(f"mode = \"{scene.trigger.mode}\" with synthetic cameras in a scene of "
                      f"{len(scene.pairs)} pairs cannot work live: each synthetic client "
                      f"numbers its frames from its own start, so the pairs' frames never "
                      f"form a set on the server",
                      file=str(scene.source_path) if scene.source_path else None,
                      key="trigger.mode",
                      hint="set mode = \"software\" (the server's trigger ticks number every "
                           "pair's frames) to rehearse with synthetic sources")
