"""The entity tree of rgbdman's Rerun recordings and how each thing is logged into it.

Entity paths, frames and units (lengths in metres; ``docs/view.md`` has the same table)::

    world                                 ViewCoordinates: the camera frame (RDF: x right, y down, z forward)
                                          or, with T_world_from_cam, a z-up world (the robot's or the twin's)
    world/camera                          Transform3D T_world_from_cam (identity when world is the camera)
    world/camera/image                    Pinhole (K, image size) and the camera image
    world/camera/image/depth              DepthImage: the cloud projected into the camera (z, metres; 0 = none)
    world/camera/image/truth              Boxes2D: ground-truth boxes, class ids and names
    world/camera/image/detections         Boxes2D: detections ("class score") or a pick's box
    world/camera/image/corners            Points2D: checkerboard corners found in the image, pixels
    world/camera/detections               Points3D: the detections' 3D positions, camera frame
    world/detections                      Points3D: the same detections' robot-frame positions
    world/camera/board_from_image         LineStrips3D: the plate's outline from the image (PnP), camera frame
    world/camera/depth_sensor             Transform3D T_cam_from_depth
    world/camera/depth_sensor/image       Pinhole: a frustum spanning the cloud's field of view
    world/camera/depth_sensor/cloud       Points3D: the cloud, depth sensor frame
    world/camera/depth_sensor/board_from_cloud  LineStrips3D: the plate found in the cloud, depth sensor frame
    world/pick/grasp                      Transform3D + axes: the grasp (link 11; x = closing direction), world
    world/pick/grasp/fingers              LineStrips3D: the open fingers, grasp frame
    world/pick/truth                      Points3D: the part's true origin, world frame
    frame                                 TextDocument: what the frame is (stem, files, counts)
    dataset/split, dataset/depth_channel  TextDocument, Image: a dataset frame's split and its 8-bit D channel
    calibration/pair                      TextDocument: the pair's status (kept, removed, rejected) and errors
    calibration/errors/...                Scalars: translation_mm, rotation_deg, reprojection_px of the pair
    pick/outcome, pick/success, pick/position_error_mm   TextDocument, Scalars (1 / 0, millimetres)

Timelines: ``frame`` (the images of a capture, dataset or ``detections.json``, or a calibration's
pairs, in order) and ``attempt`` (pick-eval's attempts). Rerun's 2D coordinates put the image's
top-left corner at (0, 0), as COCO's pixel edges do: boxes are logged as they are, and the Pinhole is
K with its principal point moved by +0.5 px (OpenCV counts from pixel centres). Lens distortion is not
drawn: the 3D view's frustum and back-projection are the undistorted pinhole.
"""

from __future__ import annotations

import math
import os
import signal
import sys
import tempfile
import time
import uuid
from collections.abc import Mapping, Sequence
from contextlib import suppress
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, Protocol
from urllib.parse import quote

import cv2
import numpy as np
import rerun as rr
from numpy.typing import ArrayLike, NDArray

from rgbdman.capture import Calibration, read_cloud
from rgbdman.depth_encoding import MM_PER_M, metres_to_depth_mm
from rgbdman.errors import ConfigError
from rgbdman.files import TMP_SUFFIX, PathLike, read_png_unchanged
from rgbdman.projection import depth_map_from_points

APPLICATION_ID = "rgbdman"
WORLD = "world"
CAMERA = "world/camera"
IMAGE = "world/camera/image"
DEPTH = "world/camera/image/depth"
TRUTH_BOXES = "world/camera/image/truth"
DETECTION_BOXES = "world/camera/image/detections"
CORNERS = "world/camera/image/corners"
DETECTIONS_CAM = "world/camera/detections"
DETECTIONS_ROBOT = "world/detections"
BOARD_FROM_IMAGE = "world/camera/board_from_image"
DEPTH_SENSOR = "world/camera/depth_sensor"
DEPTH_SENSOR_IMAGE = "world/camera/depth_sensor/image"
CLOUD = "world/camera/depth_sensor/cloud"
BOARD_FROM_CLOUD = "world/camera/depth_sensor/board_from_cloud"
PICK_GRASP = "world/pick/grasp"
PICK_FINGERS = "world/pick/grasp/fingers"
PICK_TRUTH = "world/pick/truth"
FRAME = "frame"
SPLIT = "dataset/split"
DEPTH_CHANNEL = "dataset/depth_channel"
PAIR = "calibration/pair"
PAIR_ERRORS = {
    "translation_m": ("calibration/errors/translation_mm", 1000.0),
    "rotation_deg": ("calibration/errors/rotation_deg", 1.0),
    "reprojection_px": ("calibration/errors/reprojection_px", 1.0),
}
PICK_OUTCOME = "pick/outcome"
PICK_SUCCESS = "pick/success"
PICK_POSITION_ERROR = "pick/position_error_mm"

FRAME_TIMELINE = "frame"
ATTEMPT_TIMELINE = "attempt"
#: the port of the viewer ``--spawn`` starts (Rerun's default)
SPAWN_PORT = 9876
#: the depth sensor's frustum is drawn this many pixels wide (its intrinsics are not in calibration.json)
FRUSTUM_WIDTH_PX = 640
#: how far from its centre each pinhole's image plane is drawn, metres
IMAGE_PLANE_M = 0.1
#: radius of a detection's or a part's 3D position, metres
POSITION_RADIUS_M = 0.006
#: length of the grasp's axes and of the drawn fingers, metres
GRASP_AXES_M = 0.05


class AttemptLike(Protocol):
    """What :meth:`Recorder.pick_attempt` reads of a pick attempt (:class:`rgbdman.picking.evaluate.PickAttempt`)."""

    @property
    def scene(self) -> str: ...
    @property
    def instance_id(self) -> int: ...
    @property
    def true_class(self) -> str: ...
    @property
    def detected_class(self) -> str | None: ...
    @property
    def cause(self) -> str: ...
    @property
    def position_error_m(self) -> float: ...
    @property
    def success(self) -> bool: ...


class GraspLike(Protocol):
    """What :meth:`Recorder.pick_attempt` reads of a grasp (:class:`rgbdman.picking.cell.GraspCommand`)."""

    @property
    def position_m(self) -> tuple[float, float, float]: ...
    @property
    def closing_yaw_rad(self) -> float: ...
    @property
    def opening_m(self) -> float: ...


def rerun_K(K_px: ArrayLike) -> NDArray[np.float64]:
    """An OpenCV ``K`` (pixel centres at integers) as Rerun's Pinhole takes it (pixel edges at integers).

    Example:
        >>> rerun_K([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])[:2, 2].tolist()
        [320.0, 240.0]
    """
    K = np.array(K_px, dtype=np.float64).reshape(3, 3)
    K[0, 2] += 0.5
    K[1, 2] += 0.5
    return K


def frustum_of(points_depth_m: ArrayLike, *, width_px: int = FRUSTUM_WIDTH_PX) -> tuple[NDArray[np.float64], int]:
    """A pinhole ``(K_px, height_px)`` of ``width_px`` whose image spans the cloud's field of view.

    ``points_depth_m``: ``(N, 3+)`` points in the sensor's frame (z forward), metres; those with
    z <= 0 are ignored. The square-pixel pinhole covers the range of ``x / z`` and ``y / z``
    (a depth sensor's cloud fills its image, so this is its field of view).

    Example:
        >>> K, h = frustum_of([[-0.5, -0.25, 1.0], [0.5, 0.25, 1.0], [0.0, 0.0, 2.0]], width_px=100)
        >>> K.tolist(), h
        ([[100.0, 0.0, 50.0], [0.0, 100.0, 25.0], [0.0, 0.0, 1.0]], 50)
    """
    p = np.asarray(points_depth_m, dtype=np.float64)
    p = p[p[:, 2] > 0]
    if len(p) == 0:
        return np.array([[width_px, 0, width_px / 2], [0, width_px, width_px / 2], [0, 0, 1]], float), width_px
    tx, ty = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    f = width_px / max(float(np.ptp(tx)), 1e-6)
    height = max(1, round(f * float(np.ptp(ty))))
    return np.array([[f, 0, -f * tx.min()], [0, f, -f * ty.min()], [0, 0, 1]]), height


def depth_colours(z_m: ArrayLike) -> NDArray[np.uint8]:
    """``(N, 3)`` RGB colours of depths ``(N,)``, metres: OpenCV's turbo map from near (blue) to far (red)
    over the 2nd to 98th percentile, so a few stray points do not wash the scene out.

    Example:
        >>> depth_colours([1.0, 2.0]).tolist()  # near, far
        [[48, 18, 59], [122, 4, 3]]
    """
    z = np.asarray(z_m, dtype=np.float64).reshape(-1)
    if z.size == 0:
        return np.zeros((0, 3), np.uint8)
    lo, hi = np.percentile(z, [2, 98])
    norm = np.clip((z - lo) / max(hi - lo, 1e-6) * 255, 0, 255).astype(np.uint8)
    bgr = cv2.applyColorMap(norm.reshape(-1, 1), cv2.COLORMAP_TURBO).reshape(-1, 3)
    return np.ascontiguousarray(bgr[:, ::-1])


def transform(T_parent_from_child: ArrayLike) -> rr.Transform3D:
    """The Rerun transform of a 4x4 rigid ``T_parent_from_child`` (metres), logged on the child."""
    T = np.asarray(T_parent_from_child, dtype=np.float64)
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])


@dataclass
class Recorder:
    """One Rerun recording being written: to an ``.rrd`` file, a spawned viewer and/or a web viewer.

    Open it with :meth:`open` (or :func:`rgbdman.view.recording`), log the sensors once with
    :meth:`rig`, then one frame at a time; :meth:`close` renames the finished file onto ``out``.

    Attributes:
        stream: the Rerun recording stream.
        out: the ``.rrd`` file when finished (None: no file); ``tmp`` the file being written.
        web_url: the web viewer's address (None: not served).
        calibration: the rig :meth:`rig` logged (None: no pinhole, no depth map).
        attempts: pick attempts logged so far (the ``attempt`` timeline's next value).
    """

    stream: rr.RecordingStream
    out: Path | None = None
    tmp: Path | None = None
    web_url: str | None = None
    calibration: Calibration | None = None
    attempts: int = 0
    _frustum: bool = False

    @classmethod
    def open(
        cls,
        out: PathLike | None,
        *,
        spawn: bool = False,
        serve_web: bool = False,
        host: str = "127.0.0.1",
        grpc_port: int = 9877,
        web_port: int = 9090,
    ) -> Recorder:
        """A recording to the ``out`` file (None: none), a spawned native viewer and/or a web viewer on
        ``host:web_port`` fed by a gRPC server on ``host:grpc_port``.

        Raises:
            ConfigError: ``spawn`` without a display, or a port that is taken.
        """
        stream = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4())
        rr.set_log_time_enabled(False, recording=stream)  # the timelines are frames and attempts, not wall time
        sinks: list[Any] = []
        target = tmp = None
        if out is not None:
            target = Path(out)
            target.parent.mkdir(parents=True, exist_ok=True)
            fd, name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=TMP_SUFFIX, dir=target.parent)
            os.close(fd)
            tmp = Path(name)
            sinks.append(rr.FileSink(tmp))
        if spawn:
            sinks.append(_spawn_viewer(stream))
        web_url = None
        try:
            if serve_web:
                server = rr.GrpcServerSink(bind_ip=host, port=grpc_port)
                sinks.append(server)
                rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=server.uri)
                web_url = f"http://{host}:{web_port}/?url={quote(server.uri, safe='')}"
            stream.set_sinks(*sinks)
        except (RuntimeError, ValueError) as e:
            if tmp is not None:
                tmp.unlink(missing_ok=True)
            raise ConfigError(f"cannot serve the web viewer on {host} ports {grpc_port}, {web_port}: {e}") from None
        return cls(stream, target, tmp, web_url)

    def close(self) -> Path | None:
        """Flush and end the recording; the finished file is renamed onto ``out``, which is returned."""
        self.stream.flush()
        self.stream.disconnect()
        if self.tmp is not None and self.out is not None:
            os.replace(self.tmp, self.out)
        return self.out

    def abort(self) -> None:
        """End the recording and remove the unfinished file (``out`` is left as it was)."""
        with suppress(Exception):
            self.stream.disconnect()
        if self.tmp is not None:
            self.tmp.unlink(missing_ok=True)

    def serve_forever(self) -> None:
        """Keep the web viewer's server up until Ctrl-C or SIGTERM (it lives as long as the recording).

        Call it from the main thread (it handles SIGTERM while it waits)."""
        self.stream.flush()
        previous = signal.signal(signal.SIGTERM, _interrupt)
        try:
            with suppress(KeyboardInterrupt):
                while True:
                    time.sleep(3600)
        finally:
            signal.signal(signal.SIGTERM, previous)

    # ------------------------------------------------------------ the rig and primitives

    def rig(
        self,
        calibration: Calibration | None,
        *,
        T_world_from_cam: ArrayLike | None = None,
        classes: Mapping[int, str] | None = None,
    ) -> None:
        """Log the sensors once (static): the world's axes, the camera's pose and pinhole, the depth sensor's pose.

        Args:
            calibration: the camera (K, size) and ``T_cam_from_depth``; None: the image is drawn
                without a pinhole and no cloud is projected.
            T_world_from_cam: ``(4, 4)``, metres: the camera's pose in a z-up world (the robot's base
                or the twin's world); None: the world is the camera frame.
            classes: class id -> name, for the labels and colours of boxes and points.
        """
        self.calibration = calibration
        axes = rr.ViewCoordinates.RDF if T_world_from_cam is None else rr.ViewCoordinates.RIGHT_HAND_Z_UP
        self._log(WORLD, axes, static=True)
        if classes:
            context = [rr.AnnotationInfo(id=int(i), label=str(name)) for i, name in classes.items()]
            self._log(WORLD, rr.AnnotationContext(context), static=True)
        self._log(CAMERA, transform(np.eye(4) if T_world_from_cam is None else T_world_from_cam), static=True)
        if calibration is None:
            return
        cam = calibration.camera
        pinhole = rr.Pinhole(
            image_from_camera=rerun_K(cam.K_px),
            resolution=list(cam.size),
            camera_xyz=rr.ViewCoordinates.RDF,
            image_plane_distance=IMAGE_PLANE_M,
        )
        self._log(IMAGE, pinhole, static=True)
        self._log(DEPTH_SENSOR, transform(calibration.T_cam_from_depth), static=True)

    def frame(self, index: int, text: str, *, timeline: str = FRAME_TIMELINE) -> None:
        """Move to frame ``index`` of ``timeline`` and say what the frame is (markdown, at ``frame``)."""
        self.stream.set_time(timeline, sequence=index)
        self.text(FRAME, text)

    def text(self, entity: str, text: str) -> None:
        self._log(entity, rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN))

    def scalar(self, entity: str, value: float) -> None:
        self._log(entity, rr.Scalars(float(value)))

    def clear(self, entity: str) -> None:
        """Hide what ``entity`` showed in earlier frames (and its children's)."""
        self._log(entity, rr.Clear(recursive=True))

    def image_file(self, path: PathLike) -> None:
        """The camera image from its file (PNG or JPEG bytes as they are)."""
        self._log(IMAGE, rr.EncodedImage(path=Path(path)))

    def image(self, pixels: NDArray[Any], *, entity: str = IMAGE) -> None:
        """An image ``(H, W)`` grey or ``(H, W, 3)`` RGB, uint8."""
        self._log(entity, rr.Image(np.ascontiguousarray(pixels)))

    def depth_m(self, depth_m: NDArray[np.floating]) -> None:
        """The camera-aligned depth ``(H, W)``, metres (0 = no return), stored as uint16 millimetres.

        The conversion is the dataset's (:func:`~rgbdman.depth_encoding.metres_to_depth_mm`: beyond
        65.535 m is no return).
        """
        mm, _ = metres_to_depth_mm(depth_m)
        self.depth_image(mm, meter=MM_PER_M)

    def depth_image(self, depth: NDArray[Any], *, meter: float) -> None:
        """The camera-aligned depth ``(H, W)`` in its own units: ``meter`` units a metre."""
        self._log(DEPTH, rr.DepthImage(np.ascontiguousarray(depth), meter=meter))

    def cloud(self, points_depth_m: NDArray[np.floating]) -> None:
        """The cloud ``(N, 3+)``, depth sensor frame, metres, coloured by z (:func:`depth_colours`); the sensor's
        frustum with the first one."""
        pts = np.ascontiguousarray(np.asarray(points_depth_m, dtype=np.float32)[:, :3])
        if not self._frustum and len(pts):
            K, height = frustum_of(pts)
            pinhole = rr.Pinhole(
                image_from_camera=K,
                resolution=[FRUSTUM_WIDTH_PX, height],
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=IMAGE_PLANE_M,
            )
            self._log(DEPTH_SENSOR_IMAGE, pinhole, static=True)
            self._frustum = True
        self._log(CLOUD, rr.Points3D(pts, colors=depth_colours(pts[:, 2])))

    def sensor_data(self, *, cloud: PathLike | None, depth: PathLike | None) -> None:
        """A frame's cloud and its projection into the camera (through :attr:`calibration`), or its
        aligned depth PNG (``depth_scale_m`` units); what the frame lacks is cleared."""
        cal = self.calibration
        if cloud is not None:
            points, _ = read_cloud(cloud)
            self.cloud(points)
            if cal is not None:
                self.depth_m(depth_map_from_points(points, cal.camera, cal.T_cam_from_depth))
            return
        self.clear(CLOUD)
        if depth is not None and cal is not None and cal.depth_scale_m:
            self.depth_image(read_png_unchanged(depth), meter=1.0 / cal.depth_scale_m)
        else:
            self.clear(DEPTH)

    def boxes(
        self, entity: str, boxes_px: ArrayLike, *, class_ids: Sequence[int] = (), labels: Sequence[str] = ()
    ) -> None:
        """Boxes ``(N, 4)`` ``(x1, y1, x2, y2)``, pixels, COCO pixel edges (N may be 0: nothing shown)."""
        b = np.asarray(boxes_px, dtype=np.float64).reshape(-1, 4)
        ids = list(class_ids) if class_ids else None
        self._log(entity, rr.Boxes2D(array=b, array_format=rr.Box2DFormat.XYXY, class_ids=ids, labels=list(labels)))

    def points(
        self, entity: str, positions_m: ArrayLike, *, class_ids: Sequence[int] = (), labels: Sequence[str] = ()
    ) -> None:
        """3D positions ``(N, 3)`` in the entity's frame, metres, drawn as small spheres."""
        p = np.asarray(positions_m, dtype=np.float64).reshape(-1, 3)
        ids = list(class_ids) if class_ids else None
        self._log(entity, rr.Points3D(p, radii=POSITION_RADIUS_M, class_ids=ids, labels=list(labels)))

    def points2d(self, entity: str, uv_px: ArrayLike) -> None:
        """2D points ``(N, 2)``, pixels, OpenCV pixel centres (moved by +0.5 px to Rerun's edges)."""
        self._log(entity, rr.Points2D(np.asarray(uv_px, dtype=np.float64).reshape(-1, 2) + 0.5))

    def outline(self, entity: str, corners_m: ArrayLike) -> None:
        """A closed polygon through ``(K, 3)`` corners in the entity's frame, metres."""
        c = np.asarray(corners_m, dtype=np.float64).reshape(-1, 3)
        self._log(entity, rr.LineStrips3D([np.vstack([c, c[:1]])]))

    def _log(self, entity: str, what: Any, *, static: bool = False) -> None:
        self.stream.log(entity, what, static=static)

    # ------------------------------------------------------------ what detect and pick-eval record

    def detections(self, index: int, record: Mapping[str, Any]) -> None:
        """One image of ``detections.json`` (``record``: its ``images[]`` entry, files readable as named):
        the image, its cloud (or depth), the boxes, and the 3D positions in the camera and robot frames."""
        dets = record["detections"]
        names = ", ".join(f"{d['class_name']} {d['score']:.2f}" for d in dets) or "none"
        self.frame(index, f"**{Path(record['image']).name}**: {len(dets)} detections ({names})")
        self.image_file(record["image"])
        self.sensor_data(cloud=record.get("cloud"), depth=record.get("depth"))
        ids = [int(d["class_id"]) for d in dets]
        self.boxes(
            DETECTION_BOXES,
            [d["box_px"] for d in dets],
            class_ids=ids,
            labels=[f"{d['class_name']} {d['score']:.2f}" for d in dets],
        )
        for entity, key in ((DETECTIONS_CAM, "position_cam_m"), (DETECTIONS_ROBOT, "position_robot_m")):
            kept = [d for d in dets if d.get(key) is not None]
            self.points(
                entity,
                [d[key] for d in kept],
                class_ids=[int(d["class_id"]) for d in kept],
                labels=[d["class_name"] for d in kept],
            )

    def pick_scene(self, stem: str, image: PathLike, depth_m: NDArray[np.floating]) -> None:
        """A pick-eval scene as perception saw it, at its first attempt: the image and its camera-aligned depth."""
        self.frame(self.attempts, f"**{stem}**", timeline=ATTEMPT_TIMELINE)
        self.image_file(image)
        self.depth_m(depth_m)

    def pick_attempt(
        self,
        attempt: AttemptLike,
        box_px: Sequence[float] | None,
        grasp: GraspLike | None,
        T_world_from_obj: ArrayLike,
    ) -> None:
        """One pick on the ``attempt`` timeline: the box it was planned from, the grasp pose (world
        frame), the part's true origin and the outcome (``pick/success`` 1 or 0)."""
        self.stream.set_time(ATTEMPT_TIMELINE, sequence=self.attempts)
        self.attempts += 1
        said = attempt.detected_class or "not detected"
        self.boxes(DETECTION_BOXES, [] if box_px is None else [box_px], labels=[f"{said}: {attempt.cause}"])
        self.points(PICK_TRUTH, [np.asarray(T_world_from_obj)[:3, 3]], labels=[attempt.true_class])
        if grasp is None:
            self.clear(PICK_GRASP)
        else:
            c, s = math.cos(grasp.closing_yaw_rad), math.sin(grasp.closing_yaw_rad)
            R_world_from_grasp = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            self._log(PICK_GRASP, rr.Transform3D(translation=grasp.position_m, mat3x3=R_world_from_grasp))
            self._log(PICK_GRASP, rr.TransformAxes3D(GRASP_AXES_M))
            h, up = grasp.opening_m / 2, GRASP_AXES_M
            fingers = [[[-h, 0, up], [-h, 0, 0]], [[h, 0, up], [h, 0, 0]], [[-h, 0, up], [h, 0, up]]]
            self._log(PICK_FINGERS, rr.LineStrips3D(fingers))
        err = attempt.position_error_m
        where = f"{1000 * err:.1f} mm" if math.isfinite(err) else "not measured"
        self.text(
            PICK_OUTCOME,
            f"**{attempt.scene}, part {attempt.instance_id}** ({attempt.true_class}): "
            f"**{attempt.cause}**; detected as {said}; position error {where}",
        )
        self.scalar(PICK_SUCCESS, float(attempt.success))
        if math.isfinite(err):
            self.scalar(PICK_POSITION_ERROR, 1000 * err)


def _interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt


def _spawn_viewer(stream: rr.RecordingStream) -> Any:
    """Start a native viewer (the ``rerun`` beside this Python, else on PATH) and return the sink to it.

    Raises:
        ConfigError: no display to show it on.
    """
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ConfigError(
            "--spawn needs a display and this machine has none ($DISPLAY is unset): write --out FILE.rrd and "
            "open it where there is one (rerun FILE.rrd), or use --serve-web"
        )
    beside = Path(sys.executable).parent / "rerun"
    rr.spawn(
        port=SPAWN_PORT, connect=False, executable_path=str(beside) if beside.is_file() else None, recording=stream
    )
    return rr.GrpcSink(f"rerun+http://127.0.0.1:{SPAWN_PORT}/proxy")
