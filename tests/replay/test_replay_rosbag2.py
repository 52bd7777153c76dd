"""ROS 2 bag directories (SQLite .db3 and MCAP storage) written with rosbags itself:
converted to vipose messages, T_cam_imu from /tf_static, a --camera-info override, and a
gravity-aligned attitude for Imu messages without an orientation."""

from __future__ import annotations

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from vipose.clients.camera_info import camera_info_from_intrinsics
from vipose.clients.ros2 import tf_edges_from_ros, transform_between, typestore
from vipose.protocol.poses import matrix_from_pose, quat_to_matrix
from vipose.replay.recording import RecordingError
from vipose.replay.ros2_source import Rosbag2Source
from vipose.replay.sources import open_source

T0 = 1_600_000_000_000_000_000
W, H = 40, 30
Q90Z = [0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)]


def _msgs():
    ts = typestore()
    t = ts.types
    return ts, t


def _header(t, stamp: int, frame: str):
    return t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](sec=stamp // 1_000_000_000,
                                               nanosec=stamp % 1_000_000_000), frame_id=frame)


def _tf(t, parent: str, child: str, xyz, q):
    V, Q = t["geometry_msgs/msg/Vector3"], t["geometry_msgs/msg/Quaternion"]
    return t["geometry_msgs/msg/TransformStamped"](
        header=_header(t, T0, parent), child_frame_id=child,
        transform=t["geometry_msgs/msg/Transform"](translation=V(x=xyz[0], y=xyz[1], z=xyz[2]),
                                                   rotation=Q(x=q[0], y=q[1], z=q[2], w=q[3])))


def write_bag(path, storage: StoragePlugin, *, frames: int = 4, info: bool = True,
              tf_static: bool = True) -> None:
    ts, t = _msgs()
    V, Q = t["geometry_msgs/msg/Vector3"], t["geometry_msgs/msg/Quaternion"]
    with Writer(path, version=9, storage_plugin=storage) as w:
        c_img = w.add_connection("/cam/image_raw", "sensor_msgs/msg/Image", typestore=ts)
        c_imu = w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=ts)
        c_info = w.add_connection("/cam/camera_info", "sensor_msgs/msg/CameraInfo",
                                  typestore=ts) if info else None
        c_tf = w.add_connection("/tf_static", "tf2_msgs/msg/TFMessage",
                                typestore=ts) if tf_static else None
        if c_tf is not None:  # base -> imu, base -> cam (camera optical, 90 deg about z)
            tf = t["tf2_msgs/msg/TFMessage"](transforms=[
                _tf(t, "base", "imu_link", (0.0, 0.0, 0.1), (0, 0, 0, 1)),
                _tf(t, "base", "cam_optical", (0.05, 0.0, 0.1), Q90Z)])
            w.write(c_tf, T0, ts.serialize_cdr(tf, "tf2_msgs/msg/TFMessage"))
        for i in range(frames * 10):  # 200 Hz IMU, the body's z up, still
            st = T0 + i * 5_000_000
            imu = t["sensor_msgs/msg/Imu"](
                header=_header(t, st, "imu_link"), orientation=Q(x=0, y=0, z=0, w=1),
                orientation_covariance=np.array([-1.0] + [0.0] * 8),
                angular_velocity=V(x=0.0, y=0.0, z=0.0),
                angular_velocity_covariance=np.zeros(9),
                linear_acceleration=V(x=0.0, y=9.81, z=0.0),  # "up" is the IMU's +y
                linear_acceleration_covariance=np.zeros(9))
            w.write(c_imu, st, ts.serialize_cdr(imu, "sensor_msgs/msg/Imu"))
            if i % 10 == 9:
                if c_info is not None:
                    ci = t["sensor_msgs/msg/CameraInfo"](
                        header=_header(t, st, "cam_optical"), height=H, width=W,
                        distortion_model="plumb_bob", d=np.array([-0.2, 0.05, 0, 0, 0.0]),
                        k=np.array([50.0, 0, 19.5, 0, 50.0, 14.5, 0, 0, 1]), r=np.eye(3).ravel(),
                        p=np.zeros(12), binning_x=0, binning_y=0,
                        roi=t["sensor_msgs/msg/RegionOfInterest"](
                            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
                    w.write(c_info, st, ts.serialize_cdr(ci, "sensor_msgs/msg/CameraInfo"))
                img = t["sensor_msgs/msg/Image"](
                    header=_header(t, st, "cam_optical"), height=H, width=W, encoding="rgb8",
                    is_bigendian=0, step=W * 3,
                    data=np.full(H * W * 3, 40 * (i // 10), np.uint8))
                w.write(c_img, st, ts.serialize_cdr(img, "sensor_msgs/msg/Image"))


def _by_type(source):
    out: dict[str, list] = {}
    for m in source.messages():
        out.setdefault(m.type_name, []).append(m.msg)
    return out


def test_transform_between_composes_the_tf_tree():
    T_b_imu = matrix_from_pose(np.array([0.0, 0.0, 0.1]), np.array([0, 0, 0, 1.0]))
    T_b_cam = matrix_from_pose(np.array([0.05, 0.0, 0.1]), np.array(Q90Z))
    edges = [("base", "imu_link", T_b_imu), ("base", "cam_optical", T_b_cam)]
    T = transform_between(edges, "cam_optical", "/imu_link")
    np.testing.assert_allclose(T, np.linalg.inv(T_b_cam) @ T_b_imu, atol=1e-12)
    # by hand: the IMU origin is 5 cm along base -x of the camera; base x is camera -y
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.05, 0.0], atol=1e-12)
    assert transform_between(edges, "cam_optical", "lidar") is None
    np.testing.assert_allclose(transform_between(edges, "base", "base"), np.eye(4))
    _, t = _msgs()
    tf = t["tf2_msgs/msg/TFMessage"](transforms=[_tf(t, "/base", "imu_link", (1, 2, 3),
                                                     (0, 0, 0, 1))])
    [(parent, child, T1)] = tf_edges_from_ros(tf)
    assert (parent, child) == ("base", "imu_link") and T1[2, 3] == 3


@pytest.mark.parametrize("storage", [StoragePlugin.SQLITE3, StoragePlugin.MCAP])
def test_bag_directories_play(tmp_path, storage):
    bag = tmp_path / "bag"
    write_bag(bag, storage)
    src = open_source(bag, rig="r1")
    assert isinstance(src, Rosbag2Source)
    got = _by_type(src)
    src.close()
    assert len(got["CameraImage"]) == 4 and got["CameraImage"][0].width == W
    info = got["CameraInfo"][0]
    assert info.distortion_model == "plumb_bob" and info.D[0] == -0.2
    # T_cam_imu from /tf_static: inv(T_base_cam) @ T_base_imu
    T_b_cam = matrix_from_pose(np.array([0.05, 0.0, 0.1]), np.array(Q90Z))
    T_b_imu = matrix_from_pose(np.array([0.0, 0.0, 0.1]), np.array([0, 0, 0, 1.0]))
    np.testing.assert_allclose(info.T_cam_imu, np.linalg.inv(T_b_cam) @ T_b_imu, atol=1e-9)
    # no orientation in the Imu messages: gravity-aligned (the IMU's +y maps to world +z)
    q = np.concatenate([b.orientation for b in got["ImuBatch"]])
    np.testing.assert_allclose(quat_to_matrix(q)[:, 2, 1], 1.0, atol=1e-6)
    if storage is StoragePlugin.SQLITE3:  # a .db3 of the directory opens the bag too
        (db3,) = bag.glob("*.db3")
        src = open_source(db3)
        assert len(_by_type(src)["CameraImage"]) == 4
        src.close()


def test_camera_info_file_for_a_bag_without_one(tmp_path):
    bag = tmp_path / "bag"
    write_bag(bag, StoragePlugin.SQLITE3, info=False, tf_static=False)
    T = matrix_from_pose(np.array([0.0, 0.01, 0.0]), np.array([0, 0, 0, 1.0]))
    info = camera_info_from_intrinsics((50, 50, 19.5, 14.5), (W, H), T_cam_imu=T)
    src = open_source(bag, camera_info=info)
    got = _by_type(src)
    src.close()
    (ci,) = got["CameraInfo"]
    assert ci.K[0, 0] == 50 and ci.T_cam_imu[1, 3] == 0.01 and ci.stamp_ns > 0
    with pytest.raises(RecordingError, match="metadata.yaml"):
        open_source(tmp_path)  # a directory that is not a bag
