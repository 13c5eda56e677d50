"""Scene loading: the shipped scenes load; malformed scenes are rejected naming the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.errors import ConfigError
from common.scene import load_scene, parse_scene

REPO = Path(__file__).resolve().parents[2]
SHIPPED = sorted((REPO / "common" / "scenes").glob("*.toml")) + \
    sorted((REPO / "deploy" / "scenes").glob("*.toml"))

MINIMAL = {"pairs": {"front": {"left": "synthetic://front/left",
                               "right": "synthetic://front/right"}}}


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_scenes_load(path: Path) -> None:
    scene = load_scene(path)
    assert 1 <= len(scene.pairs) <= 5
    assert len({p.face for p in scene.pairs}) == len(scene.pairs)


def test_shipped_scene_counts() -> None:
    counts = {p.stem: len(load_scene(p).pairs) for p in SHIPPED if p.parent.name == "scenes"}
    assert counts["one_pair"] == 1 and counts["four_pairs"] == 4 and counts["five_pairs"] == 5


def test_minimal_scene_defaults() -> None:
    scene = parse_scene(MINIMAL)
    assert scene.frames.width == 720 and scene.frames.fps == 25.0
    assert scene.pairs[0].rig is not None and scene.pairs[0].rig.verge_deg == 6.0


def _with(path: tuple[str, ...], value: object) -> dict:
    import copy
    data = copy.deepcopy(MINIMAL)
    node = data
    for key in path[:-1]:
        node = node.setdefault(key, {})
    node[path[-1]] = value
    return data


@pytest.mark.parametrize(("data", "key", "fragment"), [
    (_with(("frames", "fpss"), 25), "frames.fpss", "did you mean 'fps'"),
    (_with(("frames", "width"), "720"), "frames.width", "must be an integer"),
    (_with(("box", "size_m"), [1, 2]), "box.size_m", "list of 3 finite numbers"),
    (_with(("box", "size_m"), [1, -2, 1]), "box.size_m", "positive"),
    (_with(("trigger", "mode"), "sometimes"), "trigger.mode", "hardware, software, free"),
    (_with(("pairs", "frnt"), {"left": "a://", "right": "b://"}), "pairs.frnt", "front"),
    (_with(("pairs", "front", "left"), "/dev/video0"), "pairs.front.left", "source URI"),
    (_with(("pairs", "front", "rig"), {"verge_deg": 90}), "pairs.front.rig.verge_deg", "0.5..45"),
    (_with(("server", "address"), "localhost:5555"), "server.address", "tcp://"),
    (_with(("background", "key"), [0, 0, 300]), "background.key", "0-255"),
    ({"pairs": {}}, "pairs", "1 to 5"),
    (_with(("color",), 3), "color", "unknown key"),
])
def test_malformed_scene_names_the_key(data: dict, key: str, fragment: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_scene(data, file="bad.toml")
    assert info.value.key == key
    assert "bad.toml" in str(info.value) and fragment in str(info.value)


def test_missing_and_invalid_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_scene(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[box\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scene(bad)


def test_plate_image_is_resolved_next_to_the_scene(tmp_path: Path) -> None:
    scene_file = tmp_path / "s.toml"
    scene_file.write_text('[background]\nplate_image = "plates/studio.png"\n'
                          '[pairs.front]\nleft = "synthetic://front/left"\n'
                          'right = "synthetic://front/right"\n')
    scene = load_scene(scene_file)
    assert scene.background.plate_image == tmp_path / "plates" / "studio.png"
