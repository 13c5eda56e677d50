"""``relief export --format mcap``: the take as one MCAP file with the Foxglove schemas.

Written through ``foxglove-sdk`` (protobuf-encoded ``foxglove.*`` schemas, zstd chunks) on a
context of its own, with the topics of :mod:`common.export.foxglove_messages` (every pair's
color, 16-bit depth and calibration, the rig's transforms and the fused point cloud) on the
capture timestamps, so Foxglove plays the take back as it was captured. The file's metadata
names the scene and pairs; each pair's calibration (physical and rectified cameras) is
attached as JSON. Closing the writer in every case leaves a valid file ending at the last
exported frame set.
"""

from __future__ import annotations

import json

from common.export.base import Exporter
from common.export.foxglove_messages import FoxgloveTopics, PairView
from common.export.take import FrameSet
from common.geometry import StereoRig


def calibration_json(rig: StereoRig) -> bytes:
    """The physical and rectified cameras of a pair's rig, and what the depth means."""
    return json.dumps({"pair": rig.face, "calibration_id": rig.calibration_id,
                       "left": rig.left.to_dict(), "right": rig.right.to_dict(),
                       "rectified_left": rig.rect_left.to_dict(),
                       "depth": "camera z of the rectified left camera, uint16 mm, 0 = none",
                       "box": {"centre_m": list(rig.box.centre_m),
                               "size_m": list(rig.box.size_m)}}, indent=1).encode()


class McapExporter(Exporter):
    name = "mcap"

    def __init__(self, *args: object, jpeg_quality: int = 90, **kw: object) -> None:
        super().__init__(*args, **kw)  # type: ignore[arg-type]
        import foxglove
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        self.path = self.out / "take.mcap"
        self._ctx = foxglove.Context()
        self._writer = foxglove.open_mcap(
            self.path, allow_overwrite=True, context=self._ctx,
            writer_options=MCAPWriteOptions(compression=MCAPCompression.Zstd,
                                            compression_threads=0))
        self.topics = FoxgloveTopics(self._ctx, self.take.pairs, jpeg_quality=jpeg_quality)
        self._writer.write_metadata("relief", {"scene": self.take.scene.name,
                                               "pairs": ",".join(self.take.pairs)})
        self._attached: set[str] = set()
        self.files.append(self.path)
        self.sets = 0

    def write(self, fs: FrameSet) -> None:
        for pair, f in fs.frames.items():
            if pair not in self._attached:   # at the size the pair was recorded at
                self._attached.add(pair)
                self._writer.attach(log_time=f.capture_ns, create_time=f.capture_ns,
                                    name=f"{pair}_calibration.json",
                                    media_type="application/json",
                                    data=calibration_json(f.rig))
        views = [PairView(pair, f.camera, f.image.bgr, f.points, f.capture_ns)
                 for pair, f in fs.frames.items()]
        self.topics.publish(views)
        self.sets += 1
        self.index.append({"position": fs.index, "trigger_index": fs.trigger_index})

    def finish(self) -> None:
        self._writer.close()
        self.topics.close()
