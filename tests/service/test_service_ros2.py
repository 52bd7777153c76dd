"""ROS 2 both ways, on the keys zenoh-bridge-ros2dds uses, decoded and encoded with
rosbags' CDR (de)serializer, against a running service (real Zenoh on 127.0.0.1).

Out: ``[ros2] enabled`` publishes each tracking pose as a PoseStamped and a TF
message with the vipose pose's stamp, frame ids and values. In: sensor_msgs
Image, Imu and CameraInfo on bridge-style keys, relayed by Ros2SensorRelay,
drive a rig to tracked poses.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from tests.support.service import (
    FX,
    Collector,
    FakeRig,
    H,
    W,
    client,
    get_one,
    init_request,
    running,
    service_config,
    wait_for,
)
from vipose.clients.ros2_bridge import Ros2SensorRelay
from vipose.clients.sensor_publisher import SensorPublisher
from vipose.protocol.keys import init_key
from vipose.protocol.messages import ObjectPose
from vipose.service.node.config import Ros2Config

rosbags_typesys = pytest.importorskip("rosbags.typesys")

pytestmark = [pytest.mark.zenoh, pytest.mark.render, pytest.mark.timeout(90)]

TS = rosbags_typesys.get_typestore(rosbags_typesys.Stores.ROS2_HUMBLE)
T = TS.types
OBJ = "sugar_box"


class RawCollector:
    """(key, payload bytes) of every sample."""

    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []

    def __call__(self, sample) -> None:
        self.items.append((str(sample.key_expr), sample.payload.to_bytes()))


def test_tracking_poses_come_out_as_pose_stamped_and_tf(tmp_path, still_model):
    cfg = service_config(tmp_path, still_model, ros2=Ros2Config(enabled=True))
    with running(cfg) as (svc, ep), client(ep) as s, FakeRig(s) as rig:
        poses, ros_poses, tf = Collector(), RawCollector(), RawCollector()
        s.declare_subscriber(f"vipose/rig0/objects/{OBJ}/pose", poses)
        s.declare_subscriber(f"vipose_ros/rig0/{OBJ}/pose", ros_poses)
        s.declare_subscriber("tf", tf)
        wait_for(lambda: svc.registry.known("rig0"), 5, "the rig heard")
        ok, rep = get_one(s, init_key("rig0", OBJ), init_request(OBJ, rig.now()))
        assert ok and rep.ok, rep
        wait_for(lambda: len(ros_poses.items) >= 5 and len(tf.items) >= 5, 15,
                 "ROS 2 poses and TF")

    vipose = {p.stamp_ns: p for p in poses.messages() if p.status == "tracking"}
    for _key, data in ros_poses.items:
        msg = TS.deserialize_cdr(data, "geometry_msgs/msg/PoseStamped")
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        assert msg.header.frame_id == "cam"  # the rig's camera frame
        ref = vipose[stamp]
        assert isinstance(ref, ObjectPose)
        p, q = msg.pose.position, msg.pose.orientation
        np.testing.assert_array_equal([p.x, p.y, p.z], ref.position)
        np.testing.assert_array_equal([q.x, q.y, q.z, q.w], ref.orientation)
    for _key, data in tf.items:
        msg = TS.deserialize_cdr(data, "tf2_msgs/msg/TFMessage")
        [t] = msg.transforms
        stamp = t.header.stamp.sec * 1_000_000_000 + t.header.stamp.nanosec
        assert (t.header.frame_id, t.child_frame_id) == ("cam", f"rig0/{OBJ}")
        tr = t.transform.translation
        np.testing.assert_array_equal([tr.x, tr.y, tr.z], vipose[stamp].position)


def _header(stamp_ns: int, frame_id: str):
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec,
                                                                            nanosec=nanosec),
                                    frame_id=frame_id)


def _vec(x: float, y: float, z: float):
    return T["geometry_msgs/msg/Vector3"](x=x, y=y, z=z)


def ros_camera_info(stamp_ns: int) -> bytes:
    K = np.array([FX, 0, (W - 1) / 2, 0, FX, (H - 1) / 2, 0, 0, 1], dtype=np.float64)
    msg = T["sensor_msgs/msg/CameraInfo"](
        header=_header(stamp_ns, "camera_optical"), height=H, width=W,
        distortion_model="plumb_bob", d=np.zeros(5), k=K, r=np.eye(3).ravel(),
        p=np.zeros(12), binning_x=0, binning_y=0,
        roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                  do_rectify=False))
    return bytes(TS.serialize_cdr(msg, "sensor_msgs/msg/CameraInfo"))


def ros_imu(stamp_ns: int) -> bytes:
    msg = T["sensor_msgs/msg/Imu"](
        header=_header(stamp_ns, "imu_link"),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        orientation_covariance=np.zeros(9), angular_velocity=_vec(0.0, 0.0, 0.0),
        angular_velocity_covariance=np.zeros(9), linear_acceleration=_vec(0.0, 0.0, 9.81),
        linear_acceleration_covariance=np.zeros(9))
    return bytes(TS.serialize_cdr(msg, "sensor_msgs/msg/Imu"))


def ros_image(stamp_ns: int, pixels: np.ndarray) -> bytes:
    msg = T["sensor_msgs/msg/Image"](header=_header(stamp_ns, "camera_optical"), height=H,
                                     width=W, encoding="rgb8", is_bigendian=0, step=W * 3,
                                     data=pixels.reshape(-1))
    return bytes(TS.serialize_cdr(msg, "sensor_msgs/msg/Image"))


def test_bridged_ros2_sensor_topics_drive_a_rig_to_tracked_poses(tmp_path, still_model):
    cfg = service_config(tmp_path, still_model)
    pixels = np.random.default_rng(1).integers(0, 255, (H, W, 3), dtype=np.uint8)
    with running(cfg) as (svc, ep), client(ep) as s:
        pub = SensorPublisher(s, "rosrig", info_period=0)
        relay = Ros2SensorRelay(pub, {"image": "/camera/image_raw", "imu": "/imu/data",
                                      "info": "/camera/camera_info"}, encoding="raw")
        # the ROS 2 side, as zenoh-bridge-ros2dds forwards it: topic /a/b on key a/b
        # (on the relay's own session: peers on loopback do not route for each other)
        img = s.declare_publisher("camera/image_raw")
        imu = s.declare_publisher("imu/data")
        info = s.declare_publisher("camera/camera_info")
        poses = Collector()
        s.declare_subscriber(f"vipose/rosrig/objects/{OBJ}/pose", poses)
        t = 1_000_000_000_000
        dt = 5_000_000  # IMU at 200 Hz, a frame every 10 samples

        def feed(n_frames: int) -> None:
            nonlocal t
            for _ in range(n_frames):
                for _ in range(10):
                    t += dt
                    imu.put(ros_imu(t))
                info.put(ros_camera_info(t))
                img.put(ros_image(t, pixels))

        def tracked() -> int:
            return sum(p.status == "tracking" for p in poses.messages())

        try:
            feed(3)
            wait_for(lambda: svc.registry.known("rosrig") and relay.frames >= 1, 10,
                     "the relayed rig heard")
            ok, rep = get_one(s, init_key("rosrig", OBJ), init_request(OBJ, t))
            assert ok and rep.ok, rep
            for _ in range(100):
                feed(1)
                if tracked() >= 5:
                    break
                time.sleep(0.1)
            wait_for(lambda: tracked() >= 5, 10, "tracked poses of the relayed rig")
        finally:
            relay.close()
            pub.close()
    assert relay.errors == {}
    got = poses.messages()
    assert {p.frame_id for p in got} == {"rosrig_camera"}
    assert all(p.stamp_ns % dt == 0 for p in got)  # the ROS header stamps, to the ns
    c = svc.stats.counters()
    assert c.get("camera_info_errors", 0) == 0 and c.get("imu_decode_errors", 0) == 0
    assert c["camera_info_in"] >= 1 and c["imu_batches_in"] >= 1
