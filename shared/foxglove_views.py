"""Foxglove views of the streams, written next to the raw msgpack channels of a recording.

Foxglove opens the raw channels but cannot draw them; these channels use the
standard Foxglove schemas (protobuf, encoded by ``foxglove-sdk``), so that
Foxglove's Image panel shows the camera with the lumen boxes and the heading
drawn on it, and its 3D panel the fused, VO and true tip poses as paths.
The topics, and the streams each is drawn from, are listed on :class:`FoxgloveView`.
"""

from __future__ import annotations

import dataclasses

import cv2
import foxglove
import numpy as np
from foxglove import messages as fg
from scipy.spatial.transform import Rotation

from shared.messages import (
    Frame,
    FrameEncoding,
    FusedState,
    Heading,
    LumenTracks,
    MapPose,
    Message,
    TruthPose,
    VoPose,
)

TOPIC_PREFIX = "/foxglove"
CAMERA_FRAME = "camera"
WORLD_FRAME = "world"
MAP_FRAME = "map"
JPEG_QUALITY = 90
GREEN = fg.Color(r=0.25, g=0.9, b=0.25, a=1.0)
RED = fg.Color(r=1.0, g=0.2, b=0.2, a=1.0)
AIRWAY = fg.Color(r=0.8, g=0.8, b=0.9, a=1.0)


@dataclasses.dataclass(frozen=True)
class FoxgloveMessage:
    topic: str
    schema: foxglove.Schema  # name, encoding ("protobuf"), data (a FileDescriptorSet)
    payload: bytes


# Foxglove's Timestamp.sec is a uint32 (until 2106); our stamps are int64 ns, valid far beyond.
_MAX_SEC = 2**32 - 1


def _stamp(stamp_ns: int) -> fg.Timestamp:
    """The stamp as Foxglove's; one past its range is clamped (the raw message keeps the exact one)."""
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    return (
        fg.Timestamp(sec=_MAX_SEC, nsec=999_999_999) if sec > _MAX_SEC else fg.Timestamp(sec=sec, nsec=nsec)
    )


def _encode(topic: str, message) -> FoxgloveMessage:
    return FoxgloveMessage(f"{TOPIC_PREFIX}/{topic}", type(message).get_schema(), message.encode())


def _metres(p_mm) -> tuple[float, float, float]:
    x, y, z = (float(v) / 1000.0 for v in p_mm)  # Foxglove's 3D panel is in metres
    return x, y, z


class FoxgloveView:
    """``convert(message) -> [FoxgloveMessage]``; remembers the camera matrix to project headings.

    With an airway map, :meth:`airway_scene` draws it, and each fused state's map pose is shown in it.

    The topics:

    ==========================  ==================  ==========================================
    topic                       schema              from
    ==========================  ==================  ==========================================
    /foxglove/camera            CompressedImage     frame (JPEG as is; raw frames encoded once)
    /foxglove/lumens            ImageAnnotations    lumens: boxes and SORT ids
    /foxglove/heading           ImageAnnotations    heading: the vanishing point, projected
    /foxglove/pose/fused        PoseInFrame         state (frame "world")
    /foxglove/pose/vo           PoseInFrame         vo
    /foxglove/pose/truth        PoseInFrame         truth
    /foxglove/tf                FrameTransform      world -> tip_fused, tip_vo, tip_truth;
                                                    map -> tip_map
    /foxglove/pose/map          PoseInFrame         state's map pose (frame "map"), with --airway
    /foxglove/airway            SceneUpdate         the airway map's centreline, once (--airway),
                                                    and the tip's branch label as it changes
    ==========================  ==================  ==========================================

    The map's frame ("map") is the airway map's own (a CT's), not the VO's world: the two are not
    joined by a transform, since that is exactly what the map-aided estimator estimates.

    Topics start with "/", which no bronchovo key does, so readers of the raw
    streams never mistake one for the other.
    """

    def __init__(self, airway=None) -> None:
        self._K: np.ndarray | None = None
        self.airway = airway
        self._label: str | None = None  # the tip's branch label last drawn

    def airway_scene(self, stamp_ns: int = 0) -> FoxgloveMessage | None:
        """The map's centreline, one line strip per branch, in the map frame; None without a map."""
        if self.airway is None:
            return None
        lines = [
            fg.LinePrimitive(
                type=fg.LinePrimitiveLineType.LineStrip,
                thickness=2.0,
                scale_invariant=True,
                points=[fg.Point3(x=x, y=y, z=z) for x, y, z in map(_metres, branch.points_mm)],
                color=AIRWAY,
            )
            for branch in self.airway
        ]
        entity = fg.SceneEntity(timestamp=_stamp(stamp_ns), frame_id=MAP_FRAME, id="airway", lines=lines)
        return _encode("airway", fg.SceneUpdate(entities=[entity]))

    def convert(self, message: Message) -> list[FoxgloveMessage]:
        if isinstance(message, Frame):
            return [self._image(message)]
        if isinstance(message, LumenTracks):
            return [self._lumens(message)]
        if isinstance(message, Heading):
            return [self._heading(message)]
        if isinstance(message, FusedState):
            views = self._pose("fused", message.stamp_ns, message.T_world_cam())
            if message.map is not None:
                views += self._map_pose(message.stamp_ns, message.map)
            return views
        if isinstance(message, VoPose):
            return self._pose("vo", message.stamp_ns, message.T_world_cam)
        if isinstance(message, TruthPose):
            return self._pose("truth", message.stamp_ns, message.T_world_cam)
        return []

    def _image(self, frame: Frame) -> FoxgloveMessage:
        self._K = frame.K
        if frame.encoding is FrameEncoding.JPEG:
            data = frame.data
        else:
            ok, jpeg = cv2.imencode(".jpg", frame.image(), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            data = jpeg.tobytes() if ok else b""
        image = fg.CompressedImage(
            timestamp=_stamp(frame.stamp_ns), frame_id=CAMERA_FRAME, data=data, format="jpeg"
        )
        return _encode("camera", image)

    def _lumens(self, tracks: LumenTracks) -> FoxgloveMessage:
        stamp = _stamp(tracks.stamp_ns)
        boxes, labels = [], []
        for t in tracks.tracks:
            x1, y1, x2, y2 = (float(v) for v in t.box_xyxy)
            corners = [
                fg.Point2(x=x1, y=y1),
                fg.Point2(x=x2, y=y1),
                fg.Point2(x=x2, y=y2),
                fg.Point2(x=x1, y=y2),
            ]
            boxes.append(
                fg.PointsAnnotation(
                    timestamp=stamp,
                    type=fg.PointsAnnotationType.LineLoop,
                    points=corners,
                    outline_color=GREEN,
                    thickness=2.0,
                )
            )
            labels.append(
                fg.TextAnnotation(
                    timestamp=stamp,
                    position=fg.Point2(x=x1, y=max(0.0, y1 - 2)),
                    text=f"{t.track_id} ({t.score:.2f})",
                    font_size=10.0,
                    text_color=GREEN,
                )
            )
        return _encode("lumens", fg.ImageAnnotations(timestamp=stamp, points=boxes, texts=labels))

    def _heading(self, heading: Heading) -> FoxgloveMessage:
        stamp = _stamp(heading.stamp_ns)
        circles = []
        if heading.valid and self._K is not None and heading.d_cam[2] > 0.05:
            u, v, w = self._K @ heading.d_cam
            circles.append(
                fg.CircleAnnotation(
                    timestamp=stamp,
                    position=fg.Point2(x=float(u / w), y=float(v / w)),
                    diameter=10.0,
                    thickness=2.0,
                    outline_color=RED,
                )
            )
        return _encode("heading", fg.ImageAnnotations(timestamp=stamp, circles=circles))

    def _map_pose(self, stamp_ns: int, map_pose: MapPose) -> list[FoxgloveMessage]:
        views = self._pose("map", stamp_ns, map_pose.T_map_cam, MAP_FRAME)
        label = f"{map_pose.label} ({map_pose.confidence:.0%})"
        if label != self._label:  # a label per branch change (and per percent), not per frame
            self._label = label
            x, y, z = _metres(map_pose.T_map_cam[:3, 3])
            text = fg.TextPrimitive(
                pose=fg.Pose(
                    position=fg.Vector3(x=x, y=y, z=z), orientation=fg.Quaternion(x=0, y=0, z=0, w=1)
                ),
                billboard=True,
                font_size=14.0,
                scale_invariant=True,
                color=GREEN,
                text=label,
            )
            entity = fg.SceneEntity(
                timestamp=_stamp(stamp_ns), frame_id=MAP_FRAME, id="tip_label", texts=[text]
            )
            views.append(_encode("airway", fg.SceneUpdate(entities=[entity])))
        return views

    @staticmethod
    def _pose(
        name: str, stamp_ns: int, T_frame_cam: np.ndarray, frame: str = WORLD_FRAME
    ) -> list[FoxgloveMessage]:
        stamp = _stamp(stamp_ns)
        x, y, z = _metres(T_frame_cam[:3, 3])
        position = fg.Vector3(x=x, y=y, z=z)
        qx, qy, qz, qw = (float(v) for v in Rotation.from_matrix(T_frame_cam[:3, :3]).as_quat())
        orientation = fg.Quaternion(x=qx, y=qy, z=qz, w=qw)
        pose = fg.PoseInFrame(
            timestamp=stamp, frame_id=frame, pose=fg.Pose(position=position, orientation=orientation)
        )
        transform = fg.FrameTransform(
            timestamp=stamp,
            parent_frame_id=frame,
            child_frame_id=f"tip_{name}",
            translation=position,
            rotation=orientation,
        )
        return [_encode(f"pose/{name}", pose), _encode("tf", transform)]
