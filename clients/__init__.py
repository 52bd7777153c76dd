"""Drone-side sensor publisher and AR-side pose client (base install only:
eclipse-zenoh, msgpack, numpy; OpenCV only for JPEG and the image/video sources).

AR / robot side:

- :class:`~vipose.clients.pose_client.PoseClient`: ``list_objects``,
  ``get_pose`` (``at_ns`` for a prediction), ``watch`` (iterator or callback),
  ``init``, ``reset``; errors :class:`~vipose.clients.pose_client.NoServiceError`
  (nobody answered) and :class:`~vipose.clients.pose_client.ServiceError` (the
  service refused or failed).
- ``vipose-pose`` (:mod:`vipose.clients.pose_cli`).
- :mod:`vipose.clients.ar`: ``T_co`` in OpenGL / ARKit / WebXR / Unity
  conventions, and gravity-aligned (z up) from the IMU attitude.
- ROS 2: :mod:`vipose.clients.ros2` (CDR conversions, rosbags),
  :mod:`vipose.clients.ros2_bridge` (poses out, bridged sensor topics in).

Drone side:

- :class:`~vipose.clients.sensor_publisher.SensorPublisher`: ``publish_frame``,
  ``publish_imu``, ``publish_camera_info`` (+ a camera info queryable).
- :mod:`vipose.clients.sources` (camera, video, image folder, EuRoC, IMU CSV),
  :mod:`vipose.clients.camera_info` (ROS / Kalibr / EuRoC calibration files),
  :mod:`vipose.clients.attitude` (gravity-aligned IMU attitude),
  :mod:`vipose.clients.streamer` (paced publishing), ``vipose-publish``
  (:mod:`vipose.clients.publish_cli`).

The names above are importable from this package directly; they are loaded on
first use, so ``import vipose.clients.sources`` does not pull in Zenoh.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # what type checkers and IDEs see; at run time __getattr__ loads them
    from .ar import (
        arkit_world_transform,
        gravity_aligned,
        opengl_model_view,
        unity_local_pose,
        webxr_reference_transform,
    )
    from .attitude import GravityAttitude
    from .camera_info import load_camera_info
    from .pose_client import (
        NoServiceError,
        PoseClient,
        PoseClientError,
        PoseWatch,
        ServiceError,
    )
    from .sensor_publisher import SensorPublisher
    from .streamer import stream

_LAZY = {
    "PoseClient": "pose_client",
    "PoseWatch": "pose_client",
    "NoServiceError": "pose_client",
    "ServiceError": "pose_client",
    "PoseClientError": "pose_client",
    "SensorPublisher": "sensor_publisher",
    "GravityAttitude": "attitude",
    "load_camera_info": "camera_info",
    "stream": "streamer",
    "arkit_world_transform": "ar",
    "gravity_aligned": "ar",
    "opengl_model_view": "ar",
    "unity_local_pose": "ar",
    "webxr_reference_transform": "ar",
}

__all__ = [
    "GravityAttitude",
    "NoServiceError",
    "PoseClient",
    "PoseClientError",
    "PoseWatch",
    "SensorPublisher",
    "ServiceError",
    "arkit_world_transform",
    "gravity_aligned",
    "load_camera_info",
    "opengl_model_view",
    "stream",
    "unity_local_pose",
    "webxr_reference_transform",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
