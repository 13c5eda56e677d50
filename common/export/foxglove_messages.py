"""Foxglove messages of a frame set: the topics the mcap export and the live view share.

One :class:`FoxgloveTopics` per sink (an mcap file, the live WebSocket server), each with its
own ``foxglove.Context`` so an export never leaks into a live server in the same process.
Per pair ``P`` (frame ``P_camera``, the pair's rectified left camera: x right, y down, z
forward, as Foxglove expects)::

    /P/color       foxglove.CompressedImage   JPEG of the full frame (black off the crop)
    /P/depth        foxglove.RawImage          16UC1 camera depth in mm, 0 = none (mcap), or
                    foxglove.CompressedImage   the same millimetres as a 16-bit grey PNG (live)
    /P/calibration  foxglove.CameraCalibration the rectified camera (K, P; no distortion)
    /tf             foxglove.FrameTransforms   world -> every P_camera (the rig)
    /points         foxglove.PointCloud        the fused colored cloud in world metres

all stamped with the capture instants (a frame's own, the set's earliest for ``/tf`` and
``/points``). Points come from ``common.points`` (the one height -> world conversion), so
the cloud here is the cloud the PLY export writes; a sink with a point budget (the live
view) keeps each pair's points on a coarser pixel grid. A message is encoded only for a
channel that has a sink (for the live view: a subscribed client).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from common.camera import PinholeCamera
from common.errors import CodecError
from common.points import PairPoints, depth_image_mm

log = logging.getLogger(__name__)

WORLD_FRAME = "world"
#: packed point layout of /points: x, y, z float32 then r, g, b, a uint8 (16 bytes)
POINT_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"),
                        ("green", "u1"), ("blue", "u1"), ("alpha", "u1")])


def camera_frame_id(pair: str) -> str:
    return f"{pair}_camera"


@dataclass(frozen=True)
class PairView:
    """What the topics need of one pair-frame: its camera, color and points."""

    pair: str
    camera: PinholeCamera
    bgr: NDArray[np.uint8]
    points: PairPoints
    capture_ns: int


def _stamp(ns: int) -> object:
    from foxglove.messages import Timestamp
    return Timestamp(sec=int(ns // 1_000_000_000), nsec=int(ns % 1_000_000_000))


def thin_points(points: PairPoints, max_points: int | None) -> PairPoints:
    """``points`` on the coarsest pixel grid (every s-th column and row, s the least step
    that leaves at most ``max_points``); all of them when ``max_points`` is None."""
    n = len(points)
    if max_points is None or n <= max_points:
        return points
    step = max(2, int(np.ceil(np.sqrt(n / max(max_points, 1)))))
    while True:
        keep = (points.pixels[:, 0] % step == 0) & (points.pixels[:, 1] % step == 0)
        if int(keep.sum()) <= max_points:
            break
        step += 1
    return PairPoints(points.face, points.points_m[keep], points.colors_rgb[keep],
                      points.pixels[keep], points.depth_m[keep])


def depth_png(mm: NDArray[np.uint16]) -> bytes:
    """A 16-bit grey PNG of a (H, W) uint16 depth image (lossless; zlib level 1: speed)."""
    ok, png = cv2.imencode(".png", mm, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise CodecError("PNG encoding of a depth image failed")
    return png.tobytes()


def packed_cloud(points_m: NDArray[np.float32], colors_rgb: NDArray[np.uint8]) -> bytes:
    """The /points payload: POINT_DTYPE records, alpha 255."""
    rec = np.empty(len(points_m), POINT_DTYPE)
    rec["x"], rec["y"], rec["z"] = points_m[:, 0], points_m[:, 1], points_m[:, 2]
    rec["red"], rec["green"], rec["blue"] = colors_rgb[:, 0], colors_rgb[:, 1], \
        colors_rgb[:, 2]
    rec["alpha"] = 255
    return rec.tobytes()


class FoxgloveTopics:
    """The channels of one sink and the messages of a frame set on them."""

    def __init__(self, context: object, pairs: Sequence[str], *, jpeg_quality: int = 90,
                 compressed_depth: bool = False, max_points_per_pair: int | None = None
                 ) -> None:
        """``compressed_depth``: /P/depth as a 16-bit PNG CompressedImage (else RawImage);
        ``max_points_per_pair``: the cloud's budget per pair (None: every point)."""
        from foxglove.channels import (
            CameraCalibrationChannel,
            CompressedImageChannel,
            FrameTransformsChannel,
            PointCloudChannel,
            RawImageChannel,
        )
        self.pairs = list(pairs)
        self.jpeg_quality = jpeg_quality
        self.compressed_depth = compressed_depth
        self.max_points_per_pair = max_points_per_pair
        self.color = {p: CompressedImageChannel(f"/{p}/color", context=context)
                       for p in self.pairs}
        depth_channel = CompressedImageChannel if compressed_depth else RawImageChannel
        self.depth = {p: depth_channel(f"/{p}/depth", context=context) for p in self.pairs}
        self.calibration = {p: CameraCalibrationChannel(f"/{p}/calibration", context=context)
                            for p in self.pairs}
        self.tf = FrameTransformsChannel("/tf", context=context)
        self.points = PointCloudChannel("/points", context=context)
        self.messages = 0

    def channels(self) -> list[object]:
        return [*self.color.values(), *self.depth.values(), *self.calibration.values(),
                self.tf, self.points]

    def wanted(self) -> bool:
        """Whether any sink listens (the live view skips all work when no one watches)."""
        return any(ch.has_sinks() for ch in self.channels())  # type: ignore[attr-defined]

    def close(self) -> None:
        for ch in self.channels():
            ch.close()  # type: ignore[attr-defined]

    # ---------------------------------------------------------------- messages
    @staticmethod
    def calibration_message(pair: str, camera: PinholeCamera, ns: int) -> object:
        from foxglove.messages import CameraCalibration
        K = camera.K
        P = np.concatenate([K, np.zeros((3, 1))], axis=1)
        return CameraCalibration(timestamp=_stamp(ns), frame_id=camera_frame_id(pair),
                                 width=camera.width, height=camera.height,
                                 distortion_model="plumb_bob", D=[0.0] * 5,
                                 K=[float(v) for v in K.reshape(-1)],
                                 R=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                                 P=[float(v) for v in P.reshape(-1)])

    @staticmethod
    def transforms_message(cameras: Sequence[tuple[str, PinholeCamera]], ns: int) -> object:
        """world -> P_camera: the camera's centre and its camera-to-world rotation R^T."""
        from foxglove.messages import FrameTransform, FrameTransforms, Quaternion, Vector3
        out = []
        for pair, cam in cameras:
            c = cam.centre_m
            q = Rotation.from_matrix(cam.R.T).as_quat()   # x, y, z, w
            out.append(FrameTransform(timestamp=_stamp(ns), parent_frame_id=WORLD_FRAME,
                                      child_frame_id=camera_frame_id(pair),
                                      translation=Vector3(x=float(c[0]), y=float(c[1]),
                                                          z=float(c[2])),
                                      rotation=Quaternion(x=float(q[0]), y=float(q[1]),
                                                          z=float(q[2]), w=float(q[3]))))
        return FrameTransforms(transforms=out)

    def color_message(self, view: PairView) -> object:
        from foxglove.messages import CompressedImage
        ok, jpg = cv2.imencode(".jpg", view.bgr, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            raise CodecError(f"pair '{view.pair}': JPEG encoding of the color failed")
        return CompressedImage(timestamp=_stamp(view.capture_ns),
                               frame_id=camera_frame_id(view.pair), data=jpg.tobytes(),
                               format="jpeg")

    def depth_message(self, view: PairView) -> object:
        from foxglove.messages import CompressedImage, RawImage
        w, h = view.camera.width, view.camera.height
        mm = depth_image_mm(view.points, w, h)
        if self.compressed_depth:
            return CompressedImage(timestamp=_stamp(view.capture_ns),
                                   frame_id=camera_frame_id(view.pair), data=depth_png(mm),
                                   format="png")
        return RawImage(timestamp=_stamp(view.capture_ns), frame_id=camera_frame_id(view.pair),
                        width=w, height=h, encoding="16UC1", step=2 * w, data=mm.tobytes())

    @staticmethod
    def cloud_message(points_m: NDArray[np.float32], colors_rgb: NDArray[np.uint8],
                      ns: int) -> object:
        from foxglove.messages import (
            PackedElementField,
            PackedElementFieldNumericType,
            PointCloud,
            Pose,
            Quaternion,
            Vector3,
        )
        f32, u8 = PackedElementFieldNumericType.Float32, PackedElementFieldNumericType.Uint8
        fields = [PackedElementField(name=n, offset=POINT_DTYPE.fields[n][1],
                                     type=f32 if POINT_DTYPE.fields[n][0].kind == "f" else u8)
                  for n in POINT_DTYPE.names or ()]
        return PointCloud(timestamp=_stamp(ns), frame_id=WORLD_FRAME,
                          pose=Pose(position=Vector3(x=0.0, y=0.0, z=0.0),
                                    orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                          point_stride=POINT_DTYPE.itemsize, fields=fields,
                          data=packed_cloud(points_m, colors_rgb))

    # ---------------------------------------------------------------- one frame set
    @staticmethod
    def _log(channel: Any, make: Callable[[], object], ns: int) -> int:
        """Encode and log one message if the channel has a sink; 1 if it was logged."""
        if not channel.has_sinks():
            return 0
        channel.log(make(), log_time=ns)
        return 1

    def publish(self, views: Sequence[PairView]) -> int:
        """Log the messages of one frame set (log time = capture time) on every channel
        that has a sink; returns how many."""
        if not views:
            return 0
        ns = min(v.capture_ns for v in views)
        n = self._log(self.tf, lambda: self.transforms_message(
            [(v.pair, v.camera) for v in views], ns), ns)
        for v in views:
            if v.pair not in self.color:
                continue
            n += self._log(self.calibration[v.pair], lambda v=v: self.calibration_message(
                v.pair, v.camera, v.capture_ns), v.capture_ns)
            n += self._log(self.color[v.pair], lambda v=v: self.color_message(v),
                           v.capture_ns)
            n += self._log(self.depth[v.pair], lambda v=v: self.depth_message(v),
                           v.capture_ns)
        n += self._log(self.points, lambda: self.fused_cloud_message(views, ns), ns)
        self.messages += n
        return n

    def fused_cloud_message(self, views: Sequence[PairView], ns: int) -> object:
        """/points of a set: every pair's points (within the budget), in view order."""
        parts = [thin_points(v.points, self.max_points_per_pair) for v in views]
        return self.cloud_message(np.concatenate([p.points_m for p in parts]),
                                  np.concatenate([p.colors_rgb for p in parts]), ns)
