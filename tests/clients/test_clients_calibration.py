"""Camera calibration files (ROS camera_info, Kalibr camchain, EuRoC sensor.yaml),
the YAML subset reader, the IMU CSV reader and the gravity-aligned attitude."""

from __future__ import annotations

import numpy as np
import pytest

from tests.support.clients import EUROC_CAM_YAML, EUROC_IMU_YAML
from vipose.clients.attitude import GravityAttitude, quat_from_up
from vipose.clients.camera_info import CalibrationError, load_body_transform, load_camera_info
from vipose.clients.image_codec import _png_zlib, encode_image
from vipose.clients.sources import SourceError, imu_orientation, read_imu_csv
from vipose.clients.yaml_lite import YamlLiteError, loads
from vipose.protocol import CameraInfo, codec
from vipose.protocol.poses import quat_to_matrix

# What ROS camera_calibration writes (ost.yaml), comments and all.
ROS_YAML = """\
image_width: 640
image_height: 480
camera_name: narrow_stereo   # a comment
camera_matrix:
  rows: 3
  cols: 3
  data: [ 600.5,   0.  , 320.25,
           0.  , 601.0 , 239.5 ,
           0.  ,   0.  ,   1.  ]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.1, 0.02, 0.001, -0.0005, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1., 0., 0., 0., 1., 0., 0., 0., 1.]
projection_matrix:
  rows: 3
  cols: 4
  data: [600.5, 0., 320.25, 0., 0., 601.0, 239.5, 0., 0., 0., 1., 0.]
"""

# Kalibr's camchain-imucam output (EuRoC's values): sequences at the key's indent.
KALIBR_YAML = """\
cam0:
  T_cam_imu:
  - [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975]
  - [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768]
  - [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949]
  - [0.0, 0.0, 0.0, 1.0]
  cam_overlaps: [1]
  camera_model: pinhole
  distortion_coeffs: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
  distortion_model: radtan
  intrinsics: [458.654, 457.296, 367.215, 248.375]
  resolution: [752, 480]
  rostopic: /cam0/image_raw
  timeshift_cam_imu: 0.0
cam1:
  T_cam_imu:
  - [1.0, 0.0, 0.0, 0.1]
  - [0.0, 1.0, 0.0, 0.0]
  - [0.0, 0.0, 1.0, 0.0]
  - [0.0, 0.0, 0.0, 1.0]
  camera_model: pinhole
  distortion_coeffs: [0.1, 0.01, -0.001, 0.0001]
  distortion_model: equidistant
  intrinsics: [400, 401, 320, 240]
  resolution: [640, 480]
"""

EUROC_T_BS = np.array([
    [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
    [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
    [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
    [0.0, 0.0, 0.0, 1.0],
])


def test_yaml_subset():
    doc = loads("""%YAML:1.0
---
a: 1
b: -2.5e-3   # comment
c: "x # not a comment"
d: 'it''s'
e: [1, [2, 3], {k: v, n: 4}]
f:
  - 1
  - [2, 3]
  - key: val
    other: true
g:
- null
- ~
h: !!opencv-matrix
  rows: 1
  data: [1.,
         2.]
i: plain text
""")
    assert doc == {"a": 1, "b": -2.5e-3, "c": "x # not a comment", "d": "it's",
                   "e": [1, [2, 3], {"k": "v", "n": 4}],
                   "f": [1, [2, 3], {"key": "val", "other": True}], "g": [None, None],
                   "h": {"rows": 1, "data": [1.0, 2.0]}, "i": "plain text"}
    assert loads('{"json": [1, 2]}') == {"json": [1, 2]}
    assert loads("") is None
    for bad in ("a: [1, 2", "a: |\n  text", "a: &x 1", "a: 1\na: 2", "a: 1\n   b: 2",
                "a: 1\n---\nb: 2"):
        with pytest.raises(YamlLiteError):
            loads(bad)


def test_ros_camera_info(tmp_path):
    p = tmp_path / "ost.yaml"
    p.write_text(ROS_YAML)
    info = load_camera_info(p, frame_id="cam")
    assert (info.width, info.height, info.frame_id) == (640, 480, "cam")
    np.testing.assert_allclose(info.K, [[600.5, 0, 320.25], [0, 601.0, 239.5], [0, 0, 1]])
    assert info.distortion_model == "plumb_bob"
    np.testing.assert_allclose(info.D, [-0.1, 0.02, 0.001, -0.0005, 0.0])
    assert info.T_cam_imu is None
    back = codec.decode(codec.encode(info), CameraInfo)  # valid on the wire
    np.testing.assert_array_equal(back.K, info.K)


def test_kalibr_camchain(tmp_path):
    p = tmp_path / "camchain-imucam.yaml"
    p.write_text(KALIBR_YAML)
    info = load_camera_info(p)  # cam0 by default
    assert (info.width, info.height) == (752, 480)
    np.testing.assert_allclose(info.K, [[458.654, 0, 367.215], [0, 457.296, 248.375], [0, 0, 1]])
    assert info.distortion_model == "plumb_bob"  # radtan k1 k2 p1 p2 + k3 = 0
    np.testing.assert_allclose(info.D, [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05, 0])
    np.testing.assert_allclose(info.T_cam_imu, EUROC_T_BS, atol=1e-6)
    cam1 = load_camera_info(p, camera="cam1")
    assert cam1.distortion_model == "equidistant" and cam1.D.shape == (4,)
    np.testing.assert_allclose(cam1.T_cam_imu[:3, 3], [0.1, 0, 0])
    with pytest.raises(CalibrationError, match="no camera 'cam7'"):
        load_camera_info(p, camera="cam7")


def test_euroc_sensor_yaml(tmp_path):
    (tmp_path / "cam.yaml").write_text(EUROC_CAM_YAML)
    info = load_camera_info(tmp_path / "cam.yaml")
    assert (info.width, info.height) == (64, 48)
    # T_BS is camera -> body (= IMU for EuRoC): T_cam_imu is its inverse
    np.testing.assert_allclose(info.T_cam_imu, np.linalg.inv(EUROC_T_BS), atol=1e-6)
    np.testing.assert_array_equal(info.T_cam_imu[3], [0, 0, 0, 1])
    (tmp_path / "imu.yaml").write_text(EUROC_IMU_YAML)
    T_bi = load_body_transform(tmp_path / "imu.yaml")
    np.testing.assert_array_equal(T_bi, np.eye(4))
    # an IMU that is not the body frame: T_cam_imu = inv(T_BS_cam) @ T_BS_imu
    T_bi[:3, 3] = [0.0, 0.0, 0.05]
    shifted = load_camera_info(tmp_path / "cam.yaml", T_body_imu=T_bi)
    np.testing.assert_allclose(shifted.T_cam_imu, np.linalg.inv(EUROC_T_BS) @ T_bi, atol=1e-6)


@pytest.mark.parametrize("text, match", [
    ("foo: 1\n", "not a known calibration layout"),
    ("cam0:\n  intrinsics: [1, 2, 3]\n  resolution: [640, 480]\n", "intrinsics"),
    ("cam0:\n  intrinsics: [1, 1, 1, 1]\n  resolution: [640, 480]\n  camera_model: omni\n",
     "camera_model"),
    (ROS_YAML.replace("plumb_bob", "fisheye62"), "not supported"),
    (ROS_YAML.replace("data: [-0.1, 0.02, 0.001, -0.0005, 0.0]", "data: [1, 2]"),
     "needs 5"),
    ("a: [1,\n", "unclosed"),
])
def test_bad_calibrations(tmp_path, text, match):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(CalibrationError, match=match):
        load_camera_info(p)
    with pytest.raises(CalibrationError, match="cannot read"):
        load_camera_info(tmp_path / "missing.yaml")


def test_imu_csv_and_integrated_attitude(tmp_path):
    # EuRoC-like: still, x up (accel +g on x), turning about x (the up axis).
    n = 400
    st = 1_403_636_579_000_000_000 + np.arange(n, dtype=np.int64) * 5_000_000
    rows = ["#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
            "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"]
    rows += [f"{t},0.5,0,0,9.81,0,0" for t in st[::-1]]  # reversed: the reader sorts
    p = tmp_path / "data.csv"
    p.write_text("\n".join(rows) + "\n")
    imu = read_imu_csv(p)
    np.testing.assert_array_equal(imu.stamp_ns, st)  # exact 19-digit ints
    assert imu.orientation is None
    np.testing.assert_allclose(imu.gyro[0], [0.5, 0, 0])
    np.testing.assert_allclose(imu.accel[0], [9.81, 0, 0])
    q = imu_orientation(imu, "integrate")
    R = quat_to_matrix(q)
    # body x (up) maps to world +z at every sample; heading turns 0.5 rad/s * 2 s
    np.testing.assert_allclose(R[:, :, 0] @ [0, 0, 1], 1.0, atol=1e-6)
    yaw_end = np.arctan2(R[-1][1, 1], R[-1][0, 1])  # where body y went in the xy plane
    yaw_0 = np.arctan2(R[0][1, 1], R[0][0, 1])
    assert abs(np.angle(np.exp(1j * (yaw_end - yaw_0))) - 0.5 * (n - 1) * 0.005) < 1e-3
    ident = imu_orientation(imu, "identity")
    np.testing.assert_array_equal(ident[0], [0, 0, 0, 1])
    # with orientation columns the file's attitude is used
    p.write_text("\n".join(f"{t},0,0,0,0,0,9.81,0,0,0.7071068,0.7071068" for t in st) + "\n")
    np.testing.assert_allclose(imu_orientation(read_imu_csv(p))[0], [0, 0, 0.7071068, 0.7071068],
                               atol=1e-6)
    p.write_text("1,2,3\n")
    with pytest.raises(SourceError, match="7 columns"):
        read_imu_csv(p)


def test_attitude_tilt_correction_bounds_gyro_bias():
    n = 6000  # 30 s still, level, with a 0.01 rad/s gyro bias on x
    st = np.arange(n, dtype=np.int64) * 5_000_000
    accel = np.tile([0.0, 0.0, 9.81], (n, 1))
    gyro = np.tile([0.01, 0.0, 0.0], (n, 1))
    tilt = {}
    for kp in (0.0, 0.1):
        R = quat_to_matrix(GravityAttitude(kp=kp).update(st, accel, gyro)[-1])
        tilt[kp] = np.degrees(np.arccos(np.clip(R[2, 2], -1, 1)))
    assert 15 < tilt[0.0] < 19  # 0.3 rad of drift, unbounded
    assert tilt[0.1] < 6.5  # about bias / kp = 0.1 rad, and no longer growing
    np.testing.assert_allclose(quat_to_matrix(quat_from_up([0, 0, -1])) @ [0, 0, -1], [0, 0, 1],
                               atol=1e-12)


def test_image_encodings_without_and_with_opencv():
    cv2 = pytest.importorskip("cv2")
    rgb = np.zeros((6, 8, 3), dtype=np.uint8)
    rgb[..., 0] = 200  # red
    enc, data, w, h = encode_image(rgb, "raw")
    assert (enc, w, h) == ("rgb8", 8, 6) and data == rgb.tobytes()
    enc, data, _, _ = encode_image(rgb[..., ::-1], "rgb8", bgr=True)
    assert enc == "rgb8" and data == rgb.tobytes()
    for encoding in ("png", "jpeg"):
        enc, data, _, _ = encode_image(rgb, encoding)
        back = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)  # BGR
        assert abs(int(back[3, 4, 2]) - 200) < 8 and back[3, 4, 0] < 8
    back = cv2.imdecode(np.frombuffer(_png_zlib(rgb), np.uint8), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(back[..., ::-1], rgb)  # the no-OpenCV PNG is exact
    enc, data, w, h = encode_image(np.zeros((4, 5), np.uint8), "raw")  # grey -> 3 channels
    assert len(data) == 4 * 5 * 3
    with pytest.raises(ValueError):
        encode_image(np.zeros((4, 5, 3), np.float32), "raw")
