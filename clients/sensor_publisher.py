"""Drone / robot side: publish a rig's camera frames, IMU samples and intrinsics.

Keys (``<p>`` the prefix, ``<rig>`` the rig id; see :mod:`vipose.protocol.keys`):

| key | what | QoS |
|---|---|---|
| ``<p>/<rig>/camera/image`` | :class:`CameraImage` per frame | DROP, priority DATA |
| ``<p>/<rig>/imu`` | :class:`ImuBatch` | BLOCK, reliable, DATA_HIGH, express |
| ``<p>/<rig>/camera/info`` | :class:`CameraInfo`, also a queryable | BLOCK, reliable, DATA_HIGH |

Why this QoS: a frame that cannot leave in time is worth less than the next
one, so images may be dropped under congestion (the service counts gaps); an
IMU sample is never replaceable (the network's inertial window needs every
one), so IMU publishing blocks instead, at a higher priority than images, with
``express`` so a small batch is not held back for batching. The same policy as
``vipose-replay`` (``replay/replayer.py``).

Camera info for late joiners: the latest CameraInfo is re-published every
``info_period`` seconds (default 1 s) by a background thread, *and* answered
on the ``<p>/<rig>/camera/info`` queryable. Time-based rather than "every N
frames" so that a service that starts while the camera is paused, or a rig
running at 2 fps, still gets it within a second; a service can also ask for it
at once with a query. The info's ``frame_id`` is set to the publisher's
``camera_frame_id`` so that it always names the frames it describes.

Frames: ``publish_frame`` takes uint8 [H, W, 3] pixels, **RGB by default**
(numpy / PIL / imageio order); pass ``bgr=True`` for OpenCV images (the
:mod:`vipose.clients.sources` readers yield BGR). Grey [H, W] images are
repeated into 3 channels. Encodings: ``jpeg`` (default, quality
``jpeg_quality``), ``png``, ``raw`` (rgb8 / bgr8 in the input's order).

Thread safety: one thread may publish frames and another IMU at the same time
(they use different publishers); the info thread and the queryable only read
the latest CameraInfo reference.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from types import TracebackType
from typing import Any

import numpy as np
import zenoh

from vipose.protocol import CameraImage, CameraInfo, ImuBatch, codec
from vipose.protocol.keys import (
    camera_image_key,
    camera_info_key,
    imu_key,
    token_attachment,
    validate_id,
)
from vipose.protocol.limits import DEFAULT_LIMITS

from ._zenoh import SessionOrOptions, matching, open_session
from .image_codec import encode_image

__all__ = ["PublisherStats", "SensorPublisher"]

log = logging.getLogger(__name__)

_CC = zenoh.CongestionControl
_PRIO = zenoh.Priority
_RELIABLE = zenoh.Reliability.RELIABLE


@dataclasses.dataclass
class PublisherStats:
    """Counters of one :class:`SensorPublisher` since it was created.

    Attributes:
        frames: CameraImage messages published.
        frame_bytes: their encoded payload bytes, total.
        encode_s: time spent encoding frames, seconds, total.
        imu_batches: ImuBatch messages published.
        imu_samples: IMU samples in them.
        info_published: CameraInfo puts (explicit + periodic).
        info_queries: queries answered on the camera info queryable.
    """

    frames: int = 0
    frame_bytes: int = 0
    encode_s: float = 0.0
    imu_batches: int = 0
    imu_samples: int = 0
    info_published: int = 0
    info_queries: int = 0

    def as_dict(self) -> dict[str, Any]:
        """The counters as a plain dict (JSON-ready)."""
        return dataclasses.asdict(self)


class SensorPublisher:
    """Publishes one rig's sensor streams (see the module docstring for keys and QoS).

    Use as a context manager or call :meth:`close`::

        with SensorPublisher(session, "drone1") as pub:
            pub.publish_camera_info(K=K, width=640, height=480)
            pub.publish_imu(stamps, accel, gyro, orientation)
            pub.publish_frame(rgb, stamp_ns)
    """

    def __init__(
        self,
        session_or_options: SessionOrOptions,
        rig: str,
        prefix: str | None = None,
        jpeg_quality: int = 90,
        *,
        camera_frame_id: str | None = None,
        imu_frame_id: str | None = None,
        info_period: float | None = 1.0,
        token: str | None = None,
    ) -> None:
        """
        Args:
            session_or_options: an open ``zenoh.Session`` (borrowed, not closed
                here) or Zenoh options (argparse namespace from
                ``add_zenoh_arguments``, a mapping, or ``ZenohOptions``): a
                session is opened and closed with the publisher.
            rig: rig id (``[A-Za-z0-9_-]{1,64}``).
            prefix: key prefix; None: the options' ``--prefix``, else ``vipose``.
            jpeg_quality: JPEG quality 1..100 for ``encoding="jpeg"``.
            camera_frame_id: frame_id of images and camera info (default
                ``<rig>_camera``).
            imu_frame_id: frame_id of IMU batches (default ``<rig>_imu``).
            info_period: seconds between re-publications of the latest
                CameraInfo; None or 0 turns the background thread off.
            token: the rig's token (a service with ``security.pin_rigs`` drops the
                rig's samples without it): sent in the Zenoh attachment of every
                frame, IMU batch and CameraInfo (docs/security.md). Read it from a
                file (:func:`vipose.clients.tokens.read_token_file`), not from code.

        Raises:
            ProtocolError: bad rig id, prefix or options. zenoh.ZError: the
            session could not be opened.
        """
        self.rig = validate_id(rig, "rig")
        self._attachment = token_attachment(token) if token is not None else None
        if not 1 <= int(jpeg_quality) <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100, got {jpeg_quality}")
        self.jpeg_quality = int(jpeg_quality)
        self.camera_frame_id = camera_frame_id or f"{rig}_camera"
        self.imu_frame_id = imu_frame_id or f"{rig}_imu"
        self.session, self._owned, self.prefix = open_session(session_or_options, prefix)
        self.stats = PublisherStats()
        self._info: CameraInfo | None = None
        self._info_bytes: bytes | None = None
        self._lock = threading.Lock()
        self._closed = False
        self._warned_identity = False
        self._stop = threading.Event()
        self._info_thread: threading.Thread | None = None
        self.info_period = float(info_period or 0.0)
        self.image_key = camera_image_key(rig, prefix=self.prefix)
        self.info_key = camera_info_key(rig, prefix=self.prefix)
        self.imu_key = imu_key(rig, prefix=self.prefix)
        try:
            self._image_pub = self.session.declare_publisher(
                self.image_key, congestion_control=_CC.DROP, priority=_PRIO.DATA, express=False
            )
            self._imu_pub = self.session.declare_publisher(
                self.imu_key, congestion_control=_CC.BLOCK, priority=_PRIO.DATA_HIGH,
                express=True, reliability=_RELIABLE,
            )
            self._info_pub = self.session.declare_publisher(
                self.info_key, congestion_control=_CC.BLOCK, priority=_PRIO.DATA_HIGH,
                express=False, reliability=_RELIABLE,
            )
            self._info_queryable = self.session.declare_queryable(self.info_key, self._on_query)
        except BaseException:
            if self._owned:
                self.session.close()
            raise

    # ------------------------------------------------------------------ frames

    def publish_frame(
        self,
        image: np.ndarray,
        stamp_ns: int,
        encoding: str = "jpeg",
        *,
        bgr: bool = False,
    ) -> CameraImage:
        """Encode and publish one frame on ``<p>/<rig>/camera/image``.

        Args:
            image: uint8 [H, W, 3] pixels (RGB, or BGR with ``bgr=True``), or grey
                [H, W].
            stamp_ns: capture time, integer nanoseconds on the rig's sensor clock
                (the clock of the IMU stamps).
            encoding: jpeg, png or raw (see the module docstring).
            bgr: True for OpenCV's BGR order.

        Returns:
            The published message. Raises ValueError / ProtocolError for a bad
            image or stamp, MissingDependency for jpeg without OpenCV.
        """
        return self.put_frame(self.encode_frame(image, stamp_ns, encoding, bgr=bgr))

    def encode_frame(
        self,
        image: np.ndarray,
        stamp_ns: int,
        encoding: str = "jpeg",
        *,
        bgr: bool = False,
    ) -> CameraImage:
        """The CameraImage :meth:`publish_frame` would send, without sending it (so a
        paced player can encode ahead and put on time with :meth:`put_frame`)."""
        self._check_open()
        t = time.perf_counter()
        enc, data, w, h = encode_image(image, encoding, bgr=bgr, jpeg_quality=self.jpeg_quality)
        msg = CameraImage(stamp_ns=_stamp(stamp_ns), frame_id=self.camera_frame_id,
                          encoding=enc, width=w, height=h, data=data)
        self.stats.encode_s += time.perf_counter() - t
        return msg

    def put_frame(self, msg: CameraImage) -> CameraImage:
        """Publish a CameraImage (from :meth:`encode_frame`, or built by the caller)."""
        self._check_open()
        payload = codec.encode(msg)
        self._image_pub.put(payload, attachment=self._attachment)
        self.stats.frames += 1
        self.stats.frame_bytes += len(payload)
        return msg

    def publish_encoded(
        self, data: bytes, encoding: str, width: int, height: int, stamp_ns: int
    ) -> CameraImage:
        """Publish an already encoded frame (jpeg / png file bytes, or raw rgb8 / bgr8)
        without decoding it; the protocol checks the signature and raw size."""
        return self.put_frame(CameraImage(
            stamp_ns=_stamp(stamp_ns), frame_id=self.camera_frame_id, encoding=encoding,
            width=width, height=height, data=bytes(data)))

    # --------------------------------------------------------------------- IMU

    def publish_imu(
        self,
        stamps_ns: np.ndarray,
        accel: np.ndarray,
        gyro: np.ndarray,
        orientation: np.ndarray | None = None,
    ) -> int:
        """Publish IMU samples on ``<p>/<rig>/imu`` (sensor_msgs/Imu semantics).

        Args:
            stamps_ns: int [N] sample times, ns, rig sensor clock.
            accel: [N, 3] linear acceleration in the IMU frame, m/s^2, gravity
                included (a still rig reads +9.81 along "up").
            gyro: [N, 3] angular velocity in the IMU frame, rad/s.
            orientation: [N, 4] attitude ``q_wb`` (IMU -> gravity-aligned world,
                z up, xyzw). None: identity, with a warning once; prefer
                :class:`vipose.clients.attitude.GravityAttitude` for a device
                without an attitude filter.

        Returns:
            The number of ImuBatch messages sent (more than one if N exceeds the
            protocol's ``max_imu_samples``). Raises ProtocolError for bad arrays.
        """
        self._check_open()
        st = np.asarray(stamps_ns).reshape(-1)
        if st.dtype.kind not in "iu":
            raise ValueError(f"stamps_ns must be integers (ns), got dtype {st.dtype}")
        st = st.astype(np.int64)
        acc = np.asarray(accel, dtype=np.float64).reshape(-1, 3)
        gyr = np.asarray(gyro, dtype=np.float64).reshape(-1, 3)
        if orientation is None:
            if not self._warned_identity:
                log.warning("publish_imu: no orientation given; sending identity quaternions "
                            "(only right for a rig held level)")
                self._warned_identity = True
            ori = np.tile([0.0, 0.0, 0.0, 1.0], (len(st), 1))
        else:
            ori = np.asarray(orientation, dtype=np.float64).reshape(-1, 4)
        step = DEFAULT_LIMITS.max_imu_samples
        sent = 0
        for i in range(0, max(len(st), 1), step):
            sl = slice(i, i + step)
            msg = ImuBatch(frame_id=self.imu_frame_id, stamp_ns=st[sl], accel=acc[sl],
                           gyro=gyr[sl], orientation=ori[sl])
            self._imu_pub.put(codec.encode(msg), attachment=self._attachment)
            self.stats.imu_batches += 1
            self.stats.imu_samples += len(msg)
            sent += 1
        return sent

    # ------------------------------------------------------------- camera info

    def publish_camera_info(
        self,
        info: CameraInfo | None = None,
        *,
        K: np.ndarray | None = None,
        width: int | None = None,
        height: int | None = None,
        distortion_model: str = "none",
        D: np.ndarray | None = None,
        T_cam_imu: np.ndarray | None = None,
        stamp_ns: int = 0,
    ) -> CameraInfo:
        """Set the rig's intrinsics, publish them now and keep them for late joiners.

        Give either a ready ``info`` (e.g. from
        :func:`vipose.clients.camera_info.load_camera_info`) or its fields:

        Args:
            K: 3x3 intrinsics, pixels, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]].
            width, height: calibrated image size, pixels.
            distortion_model: none, plumb_bob (5), rational_polynomial (8),
                equidistant (4).
            D: distortion coefficients of that model (default none).
            T_cam_imu: 4x4 IMU -> camera (``x_cam = T_cam_imu x_imu``), metres.
            stamp_ns: time from which the calibration holds, ns (0: always).

        Returns:
            The CameraInfo now served (frame_id = ``camera_frame_id``).
        """
        self._check_open()
        if info is None:
            if K is None or width is None or height is None:
                raise ValueError("publish_camera_info needs info, or K, width and height")
            info = CameraInfo(
                stamp_ns=_stamp(stamp_ns), frame_id=self.camera_frame_id, width=width,
                height=height, K=K, distortion_model=distortion_model,
                D=np.zeros(0) if D is None else D, T_cam_imu=T_cam_imu,
            )
        elif info.frame_id != self.camera_frame_id:
            info = dataclasses.replace(info, frame_id=self.camera_frame_id)
        payload = codec.encode(info)
        with self._lock:
            self._info, self._info_bytes = info, payload
        self._put_info(payload)
        if self.info_period > 0 and self._info_thread is None:
            self._info_thread = threading.Thread(
                target=self._info_loop, name=f"vipose-info-{self.rig}", daemon=True
            )
            self._info_thread.start()
        return info

    @property
    def camera_info(self) -> CameraInfo | None:
        """The CameraInfo last set, or None."""
        return self._info

    def _put_info(self, payload: bytes) -> None:
        self._info_pub.put(payload, attachment=self._attachment)
        self.stats.info_published += 1

    def _info_loop(self) -> None:
        while not self._stop.wait(self.info_period):
            with self._lock:
                payload = self._info_bytes
            if payload is None:
                continue
            try:
                self._put_info(payload)
            except Exception as exc:  # session closing under us: stop quietly
                if not self._stop.is_set():
                    log.warning("camera info re-publication failed: %s", exc)
                return

    def _on_query(self, query: zenoh.Query) -> None:
        # Replies are sent from zenoh's callback thread: cheap (prebuilt bytes).
        with query:
            with self._lock:
                payload = self._info_bytes
            if payload is None:
                # No calibration yet: stay silent, so a service querying several
                # rigs is not handed an error for this one (it times out instead).
                return
            query.reply(self.info_key, payload, attachment=self._attachment)
            self.stats.info_queries += 1

    # ---------------------------------------------------------------- lifecycle

    def wait_for_subscribers(self, timeout: float, *, key: str = "image") -> bool:
        """Wait up to ``timeout`` seconds until a subscriber matches the ``image``,
        ``imu`` or ``info`` key; True if one does. Frames published before any
        subscriber exists are lost (images are not stored anywhere)."""
        pub = {"image": self._image_pub, "imu": self._imu_pub, "info": self._info_pub}[key]
        deadline = time.monotonic() + timeout
        while not matching(pub):
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)
        return True

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("SensorPublisher is closed")

    def close(self) -> None:
        """Stop the info thread, undeclare everything, close an owned session. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._info_thread is not None:
            self._info_thread.join(timeout=2.0)
        for entity in (self._info_queryable, self._image_pub, self._imu_pub, self._info_pub):
            try:
                entity.undeclare()
            except Exception:  # already gone with a closed session
                pass
        if self._owned:
            self.session.close()

    def __enter__(self) -> SensorPublisher:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _stamp(stamp_ns: Any) -> int:
    """An integer ns stamp; numpy ints accepted, floats refused (precision loss)."""
    if isinstance(stamp_ns, (bool, np.bool_)) or not isinstance(stamp_ns, (int, np.integer)):
        raise ValueError(f"stamp_ns must be an integer number of nanoseconds, got {stamp_ns!r}")
    return int(stamp_ns)
