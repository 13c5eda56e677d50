"""relief export round trips, each read back by a reader that is not the writer's code and
compared value by value with the take: trimesh reads the PLY, pygltflib the GLB, the mcap
library (with its protobuf decoder) the MCAP, ffprobe / ffmpeg the mkv."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from common.app.cli import main as relief
from common.export import export_take
from common.export.take import Take
from common.geometry import StereoRig
from common.points import depth_image_mm, pair_points

TOL_M = 0.05
#: the small take's frame count and size (conftest.small_take)
FRAMES = 4
W, H = 160, 128


def _export(take: Any, fmt: str, out: Path, *extra: str) -> None:
    args = ["export", *map(str, take.recordings), "--scene", str(take.scene_path), "--format",
            fmt, "--out", str(out), "--no-progress", *extra]
    assert relief(args) == 0


def _expected_sets(take: Any) -> list[dict[str, tuple]]:
    """Per trigger index: pair -> (packet, decoded frame, points), straight from the files."""
    sets: dict[int, dict[str, tuple]] = {}
    for rec in take.recordings:
        for pkt, img in take.decoded(rec):
            rig = StereoRig.from_pair(take.scene.pair(pkt.pair), take.scene,
                                      size=(pkt.width, pkt.height))
            pts = pair_points(rig.rect_left, img.bgr, img.mask, img.height01, take.scene.box,
                              pkt.pair)
            sets.setdefault(pkt.trigger_index, {})[pkt.pair] = (pkt, img, pts, rig)
    return [sets[k] for k in sorted(sets)]


def _inside(points: np.ndarray, take: Any) -> None:
    lo, hi = take.box_bounds()
    assert np.all(points >= lo - TOL_M) and np.all(points <= hi + TOL_M)


def test_ply_round_trip_through_trimesh(small_take: Any, tmp_path: Path) -> None:
    trimesh = pytest.importorskip("trimesh")
    _export(small_take, "ply", tmp_path)
    expected = _expected_sets(small_take)
    files = sorted(tmp_path.glob("frame_*.ply"))
    assert len(files) == FRAMES == len(expected)
    index = json.loads((tmp_path / "frames_ply.json").read_text())
    assert [s["trigger_index"] for s in index["frame_sets"]] == list(range(FRAMES))
    for path, exp in zip(files, expected, strict=True):
        cloud = trimesh.load(path)
        n = sum(len(e[2]) for e in exp.values())
        assert len(cloud.vertices) == n > 1000
        _inside(np.asarray(cloud.vertices), small_take)
        # pairs in scene order, each in row-major pixel order: colors are the frames' own
        rgb = np.concatenate([e[1].bgr[e[2].pixels[:, 1], e[2].pixels[:, 0]][:, ::-1]
                              for e in exp.values()])
        assert np.array_equal(np.asarray(cloud.colors)[:, :3], rgb)
        assert np.allclose(cloud.vertices, np.concatenate([e[2].points_m for e in exp.values()]),
                           atol=1e-6)


def _accessor(gltf: Any, blob: bytes, index: int, width: int) -> np.ndarray:
    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    dtype = {5121: np.uint8, 5123: "<u2", 5125: "<u4", 5126: "<f4"}[acc.componentType]
    return np.frombuffer(blob, dtype, acc.count * width,
                         view.byteOffset + (acc.byteOffset or 0)).reshape(acc.count, width)


def test_glb_texture_at_each_vertex_is_the_frames_color(small_take: Any,
                                                        tmp_path: Path) -> None:
    """pygltflib reads the GLB: every vertex is one of its pair's relief points, and the
    texture its material links, sampled at the vertex's UV (glTF: origin top-left), shows
    the color the frame has at that point's pixel; the material shows it unlit."""
    pygltflib = pytest.importorskip("pygltflib")
    _export(small_take, "glb", tmp_path)
    files = sorted(tmp_path.glob("frame_*.glb"))
    assert len(files) == FRAMES
    gltf = pygltflib.GLTF2().load(str(files[1]))
    blob = gltf.binary_blob()
    assert {n.name for n in gltf.nodes} == {p.face for p in small_take.scene.pairs}
    assert gltf.extensionsUsed == ["KHR_materials_unlit"]
    exp = _expected_sets(small_take)[1]
    linked = set()
    for mesh in gltf.meshes:
        prim = mesh.primitives[0]
        pos = _accessor(gltf, blob, prim.attributes.POSITION, 3)
        uv = _accessor(gltf, blob, prim.attributes.TEXCOORD_0, 2)
        tri = _accessor(gltf, blob, prim.indices, 1).reshape(-1, 3)
        _inside(pos, small_take)
        assert len(tri) > 100 and tri.max() < len(pos)
        # the material: unlit, base color 1 x the texture, not metallic
        material = gltf.materials[prim.material]
        assert "KHR_materials_unlit" in material.extensions
        pbr = material.pbrMetallicRoughness
        assert pbr.baseColorFactor == [1.0, 1.0, 1.0, 1.0] and pbr.metallicFactor == 0.0
        image = gltf.images[gltf.textures[pbr.baseColorTexture.index].source]
        linked.add(gltf.textures[pbr.baseColorTexture.index].source)
        assert image.mimeType == "image/jpeg"
        view = gltf.bufferViews[image.bufferView]
        tex = cv2.imdecode(np.frombuffer(blob, np.uint8, view.byteLength, view.byteOffset),
                           cv2.IMREAD_COLOR)
        # each vertex -> the pixel of the relief point it is
        _pkt, img, pts, _rig = exp[mesh.name]
        where = {p.tobytes(): i for i, p in enumerate(pts.points_m)}
        rows = np.array([where[p.tobytes()] for p in pos])
        px = pts.pixels[rows]
        th, tw = tex.shape[:2]
        tx, ty = uv[:, 0] * tw - 0.5, uv[:, 1] * th - 0.5
        # the texture is the crop: one offset for every vertex, to the pixel
        assert np.allclose(px[:, 0] - tx, px[0, 0] - tx[0], atol=1e-2)
        assert np.allclose(px[:, 1] - ty, px[0, 1] - ty[0], atol=1e-2)
        sampled = tex[np.rint(ty).astype(int), np.rint(tx).astype(int)].astype(int)
        truth = img.bgr[px[:, 1], px[:, 0]].astype(int)
        err = np.abs(sampled - truth)
        # JPEG q90 of the walker's camouflage crop: mean |error| measured 6.3-6.5 levels
        # (a one-pixel shift measures 17-20, V upside down 27-30); bound +15 %
        assert err.mean() < 7.5
    assert linked == set(range(len(gltf.images))) and len(linked) == len(gltf.meshes)


def _cloud(proto: Any) -> np.ndarray:
    assert proto.point_stride == 16
    return np.frombuffer(proto.data, np.dtype([("p", "<f4", 3), ("c", "u1", 4)]))


def _pose(transform: Any) -> tuple[np.ndarray, np.ndarray]:
    """(R camera -> world, centre) of a foxglove FrameTransform."""
    from scipy.spatial.transform import Rotation
    q = transform.rotation
    t = transform.translation
    return Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix(), np.array([t.x, t.y, t.z])


def _backproject(depth_mm: np.ndarray, K: np.ndarray, R: np.ndarray, c: np.ndarray,
                 pixels: np.ndarray) -> np.ndarray:
    """World points of ``pixels`` ((N, 2) x, y) at their depth, through K and the pose."""
    z = depth_mm[pixels[:, 1], pixels[:, 0]].astype(np.float64) / 1000.0
    rays = np.stack([pixels[:, 0], pixels[:, 1], np.ones(len(pixels))], -1) @ \
        np.linalg.inv(K).T
    return c + (rays * z[:, None]) @ R.T


def test_mcap_depth_tf_and_points_agree_with_the_take(small_take: Any, tmp_path: Path) -> None:
    """The mcap library (protobuf decoder, CRCs checked) reads the MCAP: schemas and counts,
    and per set: the depth is the frames' camera depth in mm, a pixel back-projected
    through K and /tf lands on the exported point, /points holds every point with its
    color, log times are wall-clock instants of the take."""
    reader_mod = pytest.importorskip("mcap.reader")
    decoder = pytest.importorskip("mcap_protobuf.decoder")
    _export(small_take, "mcap", tmp_path)
    pairs = [p.face for p in small_take.scene.pairs]
    take = Take(small_take.recordings, small_take.scene)
    assert take.clock_offset_ns > 1.7e18   # recorded after 2023: wall clock
    with open(tmp_path / "take.mcap", "rb") as f:
        reader = reader_mod.make_reader(f, decoder_factories=[decoder.DecoderFactory()],
                                        validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        channels = {c.topic: (summary.schemas[c.schema_id].name, c.message_encoding,
                              summary.statistics.channel_message_counts[c.id])
                    for c in summary.channels.values()}
        want = {"/tf": "foxglove.FrameTransforms", "/points": "foxglove.PointCloud"}
        for p in pairs:
            want.update({f"/{p}/color": "foxglove.CompressedImage",
                         f"/{p}/depth": "foxglove.RawImage",
                         f"/{p}/calibration": "foxglove.CameraCalibration"})
        assert {t: v[0] for t, v in channels.items()} == want
        assert all(v[1] == "protobuf" and v[2] == FRAMES for v in channels.values())
        assert summary.statistics.message_start_time == take.clock_offset_ns
        assert sorted(a.name for a in reader.iter_attachments()) == sorted(
            f"{p}_calibration.json" for p in pairs)
        expected = _expected_sets(small_take)
        got: dict[str, list[Any]] = {}
        for _schema, channel, message, proto in reader.iter_decoded_messages():
            got.setdefault(channel.topic, []).append((message, proto))
    for k, exp in enumerate(expected):
        set_ns = min(e[0].capture_ns for e in exp.values()) + take.clock_offset_ns
        # /points: every pair's points, in scene order, with the frames' colors
        message, cloud = got["/points"][k]
        assert message.log_time == set_ns
        rec = _cloud(cloud)
        assert np.array_equal(rec["p"], np.concatenate([e[2].points_m for e in exp.values()]))
        assert np.array_equal(rec["c"][:, :3],
                              np.concatenate([e[2].colors_rgb for e in exp.values()]))
        assert np.all(rec["c"][:, 3] == 255)
        tf_msg, tf = got["/tf"][k]
        assert tf_msg.log_time == set_ns
        poses = {t.child_frame_id: _pose(t) for t in tf.transforms}
        assert set(poses) == {f"{p}_camera" for p in pairs}
        for pair, (pkt, _img, pts, rig) in exp.items():
            calib = got[f"/{pair}/calibration"][k][1]
            K = np.array(calib.K).reshape(3, 3)
            assert np.allclose(K, rig.rect_left.K) and (calib.width, calib.height) == (W, H)
            depth_msg, depth = got[f"/{pair}/depth"][k]
            assert depth_msg.log_time == pkt.capture_ns + take.clock_offset_ns
            assert depth.encoding == "16UC1" and depth.step == 2 * W
            mm = np.frombuffer(depth.data, "<u2").reshape(H, W)
            assert np.array_equal(mm, depth_image_mm(pts, W, H))
            assert int((mm > 0).sum()) == len(pts) > 300
            R, c = poses[f"{pair}_camera"]
            err = np.linalg.norm(_backproject(mm, K, R, c, pts.pixels) - pts.points_m, axis=1)
            # depth in whole mm: at most 0.5 mm along a ray within ~15 deg of the axis
            assert err.max() < 0.6e-3 and np.median(err) < 0.3e-3


@pytest.mark.skipif(shutil.which("ffprobe") is None, reason="ffmpeg is not installed")
def test_mkv_has_two_tracks_and_depth_is_bit_exact(small_take: Any,
                                                    tmp_path: Path) -> None:
    _export(small_take, "mkv", tmp_path)
    expected = _expected_sets(small_take)
    for pair in [p.face for p in small_take.scene.pairs]:
        path = tmp_path / f"{pair}.mkv"
        probe = json.loads(subprocess.run(
            ["ffprobe", "-v", "error", "-count_frames", "-show_streams", "-of", "json",
             str(path)], capture_output=True, text=True, check=True).stdout)["streams"]
        video = [s for s in probe if s["codec_type"] == "video"]
        assert [s["codec_name"] for s in video] == ["h264", "ffv1"]
        assert video[1]["pix_fmt"] == "gray16le"
        # standard definition: tagged BT.601 (625-line primaries), both tracks from 0
        assert {k: video[0].get(k) for k in ("color_space", "color_primaries",
                                             "color_transfer", "color_range")} == {
            "color_space": "bt470bg", "color_primaries": "bt470bg",
            "color_transfer": "smpte170m", "color_range": "tv"}
        assert [float(s["start_time"]) for s in video] == [0.0, 0.0]
        assert [int(s["nb_read_frames"]) for s in video] == [FRAMES, FRAMES]
        attach = [s["tags"]["filename"] for s in probe if s["codec_type"] == "attachment"]
        assert sorted(attach) == ["calibration.json", "frames.json"]
        raw = subprocess.run(["ffmpeg", "-v", "error", "-i", str(path), "-map", "0:v:1", "-f",
                              "rawvideo", "-pix_fmt", "gray16le", "-"], capture_output=True,
                             check=True).stdout
        depth = np.frombuffer(raw, "<u2").reshape(FRAMES, 128, 160)
        for k, exp in enumerate(expected):
            _pkt, img, pts, rig = exp[pair]
            assert np.array_equal(depth[k], depth_image_mm(pts, 160, 128))   # lossless
            # and it is the camera depth in mm (the rig's own height -> depth)
            z = rig.height_to_depth(np.where(img.mask, img.height01, np.nan))
            ok = depth[k] > 0
            assert np.abs(depth[k][ok] / 1000.0 - z[ok]).max() <= 0.0005 + 1e-6
        color = subprocess.run(["ffmpeg", "-v", "error", "-i", str(path), "-map", "0:v:0",
                                 "-f", "rawvideo", "-pix_fmt", "bgr24", "-"],
                                capture_output=True, check=True).stdout
        frames = np.frombuffer(color, np.uint8).reshape(FRAMES, 128, 160, 3)
        img = expected[2][pair][1]
        err = np.abs(frames[2].astype(int) - img.bgr.astype(int))[img.mask].mean()
        assert err < 6.0


def test_frames_selects_positions(small_take: Any, tmp_path: Path) -> None:
    _export(small_take, "ply", tmp_path, "--frames", "1:3")
    index = json.loads((tmp_path / "frames_ply.json").read_text())["frame_sets"]
    assert [(s["position"], s["trigger_index"]) for s in index] == [(1, 1), (2, 2)]
    assert sorted(p.name for p in tmp_path.glob("*.ply")) == ["frame_000001.ply",
                                                               "frame_000002.ply"]


def test_export_result_counts_bytes(small_take: Any, tmp_path: Path) -> None:
    take = Take(small_take.recordings, small_take.scene)
    assert small_take.frames == FRAMES
    res = export_take(take, "mcap", tmp_path, progress=False)
    assert res.frame_sets == FRAMES and res.bytes == (tmp_path / "take.mcap").stat().st_size
    assert res.sets_per_s > 0


def test_mkv_color_tags_follow_the_frame_size() -> None:
    from common.export.mkv import color_tags
    assert color_tags(720, 576)["colorspace"] == "bt470bg"     # DV-PAL: BT.601 625 lines
    assert color_tags(720, 480)["color_primaries"] == "smpte170m"
    assert color_tags(1920, 1080) == {"colorspace": "bt709", "color_primaries": "bt709",
                                      "color_trc": "bt709", "color_range": "tv"}


#: the Khronos glTF validator's npm package (pinned)
GLTF_VALIDATOR = "gltf-validator@2.0.0-dev.3.10"
_VALIDATE_JS = """
const v = require("gltf-validator"); const fs = require("fs");
(async () => { const out = [];
  for (const f of process.argv.slice(1)) {
    const r = await v.validateBytes(new Uint8Array(fs.readFileSync(f)));
    out.push({file: f, errors: r.issues.numErrors, warnings: r.issues.numWarnings,
              messages: r.issues.messages.filter((m) => m.severity <= 1)});
  }
  console.log(JSON.stringify(out)); })();
"""


@pytest.mark.slow
def test_glb_passes_the_khronos_validator(small_take: Any, tmp_path: Path,
                                          request: pytest.FixtureRequest) -> None:
    """Every GLB of the take: 0 errors and 0 warnings from the Khronos glTF validator (npm;
    installed once into pytest's cache, skipped with a reason without node / npm)."""
    cache = Path(request.config.cache.mkdir("npm-gltf-validator"))
    if shutil.which("node") is None or shutil.which("npm") is None:
        pytest.skip(f"node and npm are not installed: cannot run {GLTF_VALIDATOR}")
    if not (cache / "node_modules" / "gltf-validator" / "package.json").is_file():
        try:   # offline: fail fast rather than retry for minutes
            done = subprocess.run(["npm", "install", "--no-audit", "--no-fund", "--no-save",
                                   "--fetch-retries=1", "--fetch-timeout=20000", "--prefix",
                                   str(cache), GLTF_VALIDATOR], capture_output=True,
                                  text=True, timeout=90, check=False)
        except subprocess.TimeoutExpired:
            done = None
        if done is None or done.returncode != 0:
            pytest.skip(f"the npm registry is not reachable: cannot install {GLTF_VALIDATOR}")
    _export(small_take, "glb", tmp_path)
    files = sorted(tmp_path.glob("frame_*.glb"))
    result = subprocess.run(["node", "-e", _VALIDATE_JS, *map(str, files)],
                            capture_output=True, text=True, timeout=60, check=True,
                            env={**os.environ, "NODE_PATH": str(cache / "node_modules")})
    reports = json.loads(result.stdout)
    assert len(reports) == FRAMES
    assert all(r["errors"] == 0 and r["warnings"] == 0 for r in reports), reports
