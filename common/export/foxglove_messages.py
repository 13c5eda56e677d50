"""Foxglove messages of a frame set: the topics the mcap export and the live view share.

One :class:`FoxgloveTopics` per sink (an mcap file, the live WebSocket server), each with its
own ``foxglove.Context`` so an export never leaks into a live server in the same process.
Per pair ``P`` (frame ``P_camera``, the pair's rectified left camera: x right, y down, z
forward, as Foxglove expects)::

    /P/color       foxglove.CompressedImage   JPEG of the full frame (black off the crop)
    /P/depth        foxglove.RawImage          16UC1 camera depth in mm, 0 = none
    /P/calibration  foxglove.CameraCalibration the rectified camera (K, P; no distortion)
    /tf             foxglove.FrameTransforms   world -> every P_camera (the rig)
    /points         foxglove.PointCloud        the fused colored cloud in world metres

all stamped with the capture instants (a frame's own, the set's earliest for ``/tf`` and
``/points``). Points come from ``common.points`` (the one height -> world conversion), so
the cloud here is the cloud the PLY export writes.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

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

    def __init__(self, context: object, pairs: Sequence[str], *, jpeg_quality: int = 90) -> None:
        from foxglove.channels import (
            CameraCalibrationChannel,
            CompressedImageChannel,
            FrameTransformsChannel,
            PointCloudChannel,
            RawImageChannel,
        )
        self.pairs = list(pairs)
        self.jpeg_quality = jpeg_quality
        self.color = {p: CompressedImageChannel(f"/{p}/color", context=context)
                       for p in self.pairs}
        self.depth = {p: RawImageChannel(f"/{p}/depth", context=context) for p in self.pairs}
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
            c = cam.center_m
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

    @staticmethod
    def depth_message(view: PairView) -> object:
        from foxglove.messages import RawImage
        w, h = view.camera.width, view.camera.height
        mm = depth_image_mm(view.points, w, h)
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
    def publish(self, views: Sequence[PairView]) -> int:
        """Log every message of one frame set (log time = capture time); returns how many."""
        if not views:
            return 0
        ns = min(v.capture_ns for v in views)
        n = 0
        self.tf.log(self.transforms_message([(v.pair, v.camera) for v in views], ns),
                    log_time=ns)
        n += 1
        for v in views:
            if v.pair not in self.color:
                continue
            self.calibration[v.pair].log(self.calibration_message(v.pair, v.camera,
                                                                  v.capture_ns),
                                         log_time=v.capture_ns)
            self.color[v.pair].log(self.color_message(v), log_time=v.capture_ns)
            self.depth[v.pair].log(self.depth_message(v), log_time=v.capture_ns)
            n += 3
        pts = np.concatenate([v.points.points_m for v in views])
        rgb = np.concatenate([v.points.colors_rgb for v in views])
        self.points.log(self.cloud_message(pts, rgb, ns), log_time=ns)
        n += 1
        self.messages += n
        return n
