"""ROS 2 conversions (vipose.clients.ros2) against hand-computed cases."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from vipose.clients import ros2
from vipose.protocol.messages import ObjectPose

pytest.importorskip("rosbags")
T = ros2.typestore().types


def _header(sec: int, nanosec: int, frame_id: str = "cam"):
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec,
                                                                            nanosec=nanosec),
                                    frame_id=frame_id)


def test_bridge_keys() -> None:
    assert ros2.bridge_key("/camera/image_raw") == "camera/image_raw"
    assert ros2.bridge_key("tf") == "tf"
    for bad in ("", "/", "/a//b", "/a/*", "/a/$b"):
        with pytest.raises(ValueError):
            ros2.bridge_key(bad)


def test_time_cdr_bytes_by_hand() -> None:
    t = ros2.ros_time(3_000_000_007)
    assert (t.sec, t.nanosec) == (3, 7)
    # CDR little-endian encapsulation header 00 01 00 00, then int32 sec, uint32 nanosec
    assert ros2.serialize(t, "builtin_interfaces/msg/Time") == b"\x00\x01\x00\x00" + struct.pack(
        "<iI", 3, 7)
    assert ros2.stamp_ns_from_ros(_header(3, 7)) == 3_000_000_007
    assert ros2.stamp_ns_from_ros(_header(0, 0), fallback_ns=42) == 42


def test_pose_stamped_and_tf_of_an_object_pose() -> None:
    pose = ObjectPose(rig="r", object="mug", stamp_ns=1_500_000_000, frame_id="cam_optical",
                      position=[0.1, -0.2, 0.5], orientation=[0.0, 0.0, 0.6, 0.8],
                      status="tracking", confidence=0.9)
    ps = ros2.deserialize(ros2.serialize(ros2.pose_stamped(pose), ros2.POSE_STAMPED),
                          ros2.POSE_STAMPED)
    assert (ps.header.stamp.sec, ps.header.stamp.nanosec) == (1, 500_000_000)
    assert ps.header.frame_id == "cam_optical"
    p, q = ps.pose.position, ps.pose.orientation
    assert (p.x, p.y, p.z, q.x, q.y, q.z, q.w) == (0.1, -0.2, 0.5, 0.0, 0.0, 0.6, 0.8)
    tf = ros2.deserialize(ros2.serialize(ros2.tf_message([pose]), ros2.TF_MESSAGE),
                          ros2.TF_MESSAGE)
    [t] = tf.transforms
    assert (t.header.frame_id, t.child_frame_id) == ("cam_optical", "r/mug")
    assert (t.transform.translation.z, t.transform.rotation.w) == (0.5, 0.8)


def test_deserialize_garbage_is_a_value_error() -> None:
    with pytest.raises(ValueError, match="not a CDR"):
        ros2.deserialize(b"\x00\x01\x00\x00\x01", ros2.POSE_STAMPED)


def _camera_info(k, d, model="plumb_bob"):
    return T["sensor_msgs/msg/CameraInfo"](
        header=_header(2, 0), height=4, width=6, distortion_model=model,
        d=np.asarray(d, float), k=np.asarray(k, float), r=np.eye(3).ravel(), p=np.zeros(12),
        binning_x=0, binning_y=0,
        roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                  do_rectify=False))


def test_camera_info_from_ros() -> None:
    k = [100.0, 0, 2.5, 0, 100.0, 1.5, 0, 0, 1]
    info = ros2.camera_info_from_ros(_camera_info(k, [0.1, 0.01]), T_cam_imu=np.eye(4))
    assert (info.width, info.height, info.stamp_ns, info.frame_id) == (6, 4, 2_000_000_000, "cam")
    assert info.distortion_model == "plumb_bob"
    np.testing.assert_array_equal(info.D, [0.1, 0.01, 0, 0, 0])  # padded to 5
    np.testing.assert_array_equal(info.T_cam_imu, np.eye(4))
    assert ros2.camera_info_from_ros(_camera_info(k, [])).distortion_model == "none"
    with pytest.raises(ValueError, match="uncalibrated"):
        ros2.camera_info_from_ros(_camera_info([0] * 9, []))
    with pytest.raises(ValueError, match="unsupported distortion"):
        ros2.camera_info_from_ros(_camera_info(k, [], "weird"))


def _image(encoding: str, channels: int, step_pad: int = 0):
    h, w = 2, 3
    px = np.arange(h * w * channels, dtype=np.uint8).reshape(h, w * channels)
    rows = np.concatenate([px, np.zeros((h, step_pad), np.uint8)], axis=1)
    return T["sensor_msgs/msg/Image"](header=_header(1, 0), height=h, width=w,
                                      encoding=encoding, is_bigendian=0,
                                      step=w * channels + step_pad, data=rows.reshape(-1)), px


def test_raw_images_by_hand() -> None:
    ros, px = _image("rgb8", 3, step_pad=2)  # row padding is dropped
    img = ros2.image_from_ros(ros, encoding="raw")
    assert (img.encoding, img.width, img.height) == ("rgb8", 3, 2)
    assert img.data == px.tobytes()
    ros, px = _image("bgra8", 4)
    img = ros2.image_from_ros(ros, encoding="raw")
    bgr = px.reshape(2, 3, 4)[:, :, :3]
    assert img.encoding == "bgr8" and img.data == bgr.tobytes()
    ros, px = _image("mono8", 1)
    img = ros2.image_from_ros(ros, encoding="raw")
    assert img.encoding == "bgr8" and img.data == np.repeat(px.reshape(2, 3, 1), 3, 2).tobytes()
    ros, _ = _image("yuv422", 2)
    with pytest.raises(ValueError, match="unsupported image encoding"):
        ros2.image_from_ros(ros)


def test_compressed_png_passes_through_with_its_size() -> None:
    from vipose.clients.image_codec import encode_image

    _, png, _, _ = encode_image(np.zeros((5, 7, 3), np.uint8), "png")
    ros = T["sensor_msgs/msg/CompressedImage"](header=_header(1, 0), format="png",
                                               data=np.frombuffer(png, np.uint8))
    img = ros2.image_from_ros(ros)
    assert (img.encoding, img.width, img.height, img.data) == ("png", 7, 5, png)
    ros = T["sensor_msgs/msg/CompressedImage"](header=_header(1, 0), format="tiff",
                                               data=np.frombuffer(b"II*\x00", np.uint8))
    with pytest.raises(ValueError, match="neither JPEG nor PNG"):
        ros2.image_from_ros(ros)


def _imu(q, cov0=0.0, stamp=(1, 0)):
    v = T["geometry_msgs/msg/Vector3"]
    cov = np.zeros(9)
    cov[0] = cov0
    return T["sensor_msgs/msg/Imu"](
        header=_header(*stamp, frame_id="imu"),
        orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        orientation_covariance=cov, angular_velocity=v(x=0.1, y=0.0, z=0.0),
        angular_velocity_covariance=np.zeros(9), linear_acceleration=v(x=0.0, y=0.0, z=9.8),
        linear_acceleration_covariance=np.zeros(9))


def test_imu_orientation_rules_and_batch() -> None:
    assert ros2.imu_orientation_from_ros(_imu([0, 0, 0.6, 0.8])) == pytest.approx(
        (0, 0, 0.6, 0.8))
    assert ros2.imu_orientation_from_ros(_imu([0, 0, 1.2, 1.6])) == (0, 0, 0, 1)  # not unit
    assert ros2.imu_orientation_from_ros(_imu([0, 0, 0.6, 0.8], cov0=-1)) == (0, 0, 0, 1)
    batch = ros2.imu_batch_from_ros([5, 10], [_imu([0, 0, 0, 1]), _imu([0, 0, 0.6, 0.8])])
    assert batch.frame_id == "imu" and batch.stamp_ns.tolist() == [5, 10]
    np.testing.assert_array_equal(batch.accel, [[0, 0, 9.8]] * 2)
    np.testing.assert_array_equal(batch.gyro, [[0.1, 0, 0]] * 2)
    np.testing.assert_allclose(batch.orientation, [[0, 0, 0, 1], [0, 0, 0.6, 0.8]])


def test_vipose_publish_ros2_relays_bridged_topics(capsys) -> None:
    import json
    import threading
    import time

    import zenoh

    from tests.support.clients import Collector, free_port, peer_config, wait_for
    from vipose.clients import publish_cli
    from vipose.protocol.messages import CameraImage, CameraInfo, ImuBatch

    ep = f"tcp/127.0.0.1:{free_port()}"
    bridge = zenoh.open(peer_config(listen=ep))  # stands for zenoh-bridge-ros2dds
    try:
        got = Collector()
        bridge.declare_subscriber("vipose/drone1/**", got)
        codes: list[int] = []
        cli = threading.Thread(target=lambda: codes.append(publish_cli.main(
            ["drone1", "--ros2", "--image-topic", "/cam/image", "--imu-topic", "/imu",
             "--info-topic", "/cam/info", "--encoding", "raw", "--max-frames", "2",
             "--duration", "20", "--json", "-q", "--connect", ep, "--info-period", "0"])))
        cli.start()
        k = [100.0, 0, 2.5, 0, 100.0, 1.5, 0, 0, 1]
        info = ros2.serialize(_camera_info(k, []), "sensor_msgs/msg/CameraInfo")
        imu = ros2.serialize(_imu([0, 0, 0, 1], stamp=(1, 0)), "sensor_msgs/msg/Imu")
        img = ros2.serialize(_image("rgb8", 3)[0], "sensor_msgs/msg/Image")
        deadline = time.monotonic() + 20
        while cli.is_alive() and time.monotonic() < deadline:
            for key, data in (("cam/info", info), ("imu", imu), ("cam/image", img)):
                bridge.put(key, data)
            time.sleep(0.05)
        cli.join(5)
        assert codes == [0]
        wait_for(lambda: got.of("/camera/image"), 5, "relayed frames")
    finally:
        bridge.close()
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 2 and summary["errors"] == {}
    frame = got.of("/camera/image")[0][0]
    assert isinstance(frame, CameraImage) and (frame.encoding, frame.width) == ("rgb8", 3)
    assert frame.stamp_ns == 1_000_000_000  # the ROS header's stamp
    assert isinstance(got.of("/camera/info")[0][0], CameraInfo)
    assert all(isinstance(m, ImuBatch) for m, _ in got.of("/imu"))
