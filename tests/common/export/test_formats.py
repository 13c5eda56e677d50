"""relief export round trips, each read back by a reader that is not the writer's code:
trimesh reads the PLY, pygltflib the GLB, the mcap library (with its protobuf decoder) the
MCAP, ffprobe / ffmpeg the mkv."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path
from typing import Any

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


def test_glb_round_trip_through_pygltflib(small_take: Any, tmp_path: Path) -> None:
    pygltflib = pytest.importorskip("pygltflib")
    _export(small_take, "glb", tmp_path)
    files = sorted(tmp_path.glob("frame_*.glb"))
    assert len(files) == FRAMES
    gltf = pygltflib.GLTF2().load(str(files[1]))
    blob = gltf.binary_blob()
    names = {n.name for n in gltf.nodes}
    assert names == {p.face for p in small_take.scene.pairs}
    assert len(gltf.images) == len(names)
    assert all(img.mimeType == "image/jpeg" for img in gltf.images)
    exp = _expected_sets(small_take)[1]
    for mesh in gltf.meshes:
        prim = mesh.primitives[0]
        acc = gltf.accessors[prim.attributes.POSITION]
        view = gltf.bufferViews[acc.bufferView]
        pos = np.frombuffer(blob, np.float32, acc.count * 3,
                            view.byteOffset + (acc.byteOffset or 0)).reshape(-1, 3)
        _inside(pos, small_take)
        tri = gltf.accessors[prim.indices]
        assert tri.count % 3 == 0 and tri.count // 3 > 100
        assert prim.attributes.TEXCOORD_0 is not None
        # every vertex is one of that pair's relief points (a thinned grid of them)
        pts = next(e[2] for pair, e in exp.items() if pair == mesh.name)
        d = np.abs(pos[:50, None, :] - pts.points_m[None])
        assert np.all(d.max(axis=2).min(axis=1) < 1e-6)


def test_mcap_lists_channels_schemas_and_counts(small_take: Any, tmp_path: Path) -> None:
    reader_mod = pytest.importorskip("mcap.reader")
    decoder = pytest.importorskip("mcap_protobuf.decoder")
    _export(small_take, "mcap", tmp_path)
    pairs = [p.face for p in small_take.scene.pairs]
    with open(tmp_path / "take.mcap", "rb") as f:
        reader = reader_mod.make_reader(f, decoder_factories=[decoder.DecoderFactory()])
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
        assert sorted(a.name for a in reader.iter_attachments()) == sorted(
            f"{p}_calibration.json" for p in pairs)
        expected = _expected_sets(small_take)
        clouds = 0
        for _schema, channel, message, proto in reader.iter_decoded_messages(
                topics=["/points", "/front/depth", "/tf"]):
            if channel.topic == "/points":
                exp = expected[clouds]
                n = sum(len(e[2]) for e in exp.values())
                assert proto.point_stride == 16 and len(proto.data) == 16 * n
                xyz = np.frombuffer(proto.data, np.dtype([("p", "<f4", 3), ("c", "u1", 4)]))
                _inside(xyz["p"], small_take)
                assert message.log_time == min(e[0].capture_ns for e in exp.values())
                clouds += 1
            elif channel.topic == "/front/depth":
                assert proto.encoding == "16UC1"
                assert len(proto.data) == proto.step * proto.height == 2 * 160 * 128
            else:
                assert {t.child_frame_id for t in proto.transforms} == {
                    f"{p}_camera" for p in pairs}
        assert clouds == FRAMES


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
