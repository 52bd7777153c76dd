"""Users' own camera inputs: intrinsics typed on the command line, BOM-tolerant YAML,
Kalibr's timeshift_cam_imu, image-folder stamps (fps, names only when asked, a file)."""

from __future__ import annotations

import argparse
import json
import logging

import numpy as np
import pytest

from tests.support.clients import Collector, run_cli, wait_for, write_png
from vipose.clients.camera_info import (
    CalibrationError,
    add_intrinsics_arguments,
    camera_info_from_args,
    camera_info_from_intrinsics,
    imu_stamps_on_camera_clock,
    load_camera_info,
    load_timeshift,
    timeshift_from_mapping,
)
from vipose.clients.sources import (
    ImageFolderSource,
    SourceError,
    fps_stamps,
    name_stamp_problem,
    name_stamps,
    read_stamps_file,
)

ROS_YAML = """\
image_width: 640
image_height: 480
camera_matrix:
  rows: 3
  cols: 3
  data: [500.0, 0.0, 320.0, 0.0, 501.0, 240.0, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.28, 0.07, 0.0002, 0.00002, 0.0]
"""

CAMCHAIN = """\
cam0:
  camera_model: pinhole
  intrinsics: [458.654, 457.296, 367.215, 248.375]
  resolution: [752, 480]
  distortion_model: radtan
  distortion_coeffs: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
  timeshift_cam_imu: 0.0125
  T_cam_imu:
  - [1.0, 0.0, 0.0, 0.01]
  - [0.0, 1.0, 0.0, 0.0]
  - [0.0, 0.0, 1.0, 0.0]
  - [0.0, 0.0, 0.0, 1.0]
"""


# ------------------------------------------------------------------ calibration


def test_yaml_with_a_utf8_bom_loads(tmp_path):
    path = tmp_path / "cam.yaml"
    path.write_bytes(b"\xef\xbb\xbf" + ROS_YAML.encode())
    info = load_camera_info(path)
    assert (info.width, info.height, info.distortion_model) == (640, 480, "plumb_bob")
    assert info.K[1, 1] == 501.0


def test_a_file_that_is_not_utf8_names_the_fix(tmp_path):
    path = tmp_path / "cam.yaml"
    path.write_bytes(ROS_YAML.encode("utf-16"))
    with pytest.raises(CalibrationError, match="save it as UTF-8"):
        load_camera_info(path)


def test_kalibr_timeshift_moves_imu_stamps_onto_the_camera_clock(tmp_path):
    path = tmp_path / "camchain.yaml"
    path.write_text(CAMCHAIN)
    assert load_timeshift(path) == 0.0125
    assert timeshift_from_mapping({"image_width": 1}) == 0.0  # a ROS file has none
    assert timeshift_from_mapping({"cam0": {"intrinsics": [1, 1, 1, 1]}}) == 0.0
    # t_imu = t_cam + shift: an IMU sample at 1.0125 s was taken at camera time 1.0 s
    np.testing.assert_array_equal(
        imu_stamps_on_camera_clock(np.array([1_012_500_000, 2_000_000_000]), 0.0125),
        [1_000_000_000, 1_987_500_000])
    with pytest.raises(CalibrationError, match="plausible"):
        timeshift_from_mapping({"cam0": {"intrinsics": [1] * 4, "timeshift_cam_imu": 12.5}})


def test_intrinsics_from_numbers():
    info = camera_info_from_intrinsics((500, 501, 320, 240), (640, 480),
                                       (-0.28, 0.07, 0.0002, 0.00002, 0.0))
    np.testing.assert_array_equal(info.K, [[500, 0, 320], [0, 501, 240], [0, 0, 1]])
    assert (info.width, info.height, info.distortion_model) == (640, 480, "plumb_bob")
    assert camera_info_from_intrinsics((1, 1, 1, 1), (4, 4)).distortion_model == "none"
    assert camera_info_from_intrinsics(
        (500, 500, 320, 240), (640, 480), [0.1] * 8).distortion_model == "rational_polynomial"
    eq = camera_info_from_intrinsics((500, 500, 320, 240), (640, 480), [0.1, 0.01, 0, 0],
                                     distortion_model="equidistant")
    assert eq.distortion_model == "equidistant" and eq.D.size == 4
    with pytest.raises(CalibrationError, match="--distortion-model"):
        camera_info_from_intrinsics((500, 500, 320, 240), (640, 480), [0.1, 0.01, 0, 0])
    with pytest.raises(CalibrationError, match="fx fy cx cy"):
        camera_info_from_intrinsics((500, 500, 320), (640, 480))


def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_intrinsics_arguments(p)
    return p.parse_args(list(argv))


def test_intrinsics_options_and_their_errors(tmp_path):
    assert camera_info_from_args(_args()) is None
    info = camera_info_from_args(_args("--K", "500", "501", "320", "240", "--size", "640", "480",
                                       "--D", "-0.28", "0.07", "0", "0", "0"))
    assert info is not None and info.distortion_model == "plumb_bob" and info.D[0] == -0.28
    with pytest.raises(CalibrationError, match="--size W H"):
        camera_info_from_args(_args("--K", "500", "501", "320", "240"))
    with pytest.raises(CalibrationError, match="go with --K"):
        camera_info_from_args(_args("--size", "640", "480"))
    (tmp_path / "c.yaml").write_text(ROS_YAML)
    with pytest.raises(CalibrationError, match="one way"):
        camera_info_from_args(_args("--camera-info", str(tmp_path / "c.yaml"), "--K", "1", "1",
                                    "1", "1", "--size", "4", "4"))
    assert camera_info_from_args(_args("--camera-info", str(tmp_path / "c.yaml"))).width == 640


# ---------------------------------------------------------------------- stamps


def test_name_stamps_and_when_they_make_no_sense():
    assert name_stamps(["1403636579763555584", "0007"]) == [1403636579763555584, 7]
    with pytest.raises(SourceError, match="'frame_1' is not an integer"):
        name_stamps(["0001", "frame_1"])
    assert name_stamp_problem([0]) is None
    assert name_stamp_problem([0, 50_000_000, 100_000_000]) is None  # 20 fps
    assert "frame numbers" in name_stamp_problem([0, 1, 2, 3])  # 0000.png, 0001.png, ...
    assert "frame numbers" in name_stamp_problem([0, 20_000_000_000])  # 20 s apart


def test_fps_stamps_and_stamps_files(tmp_path):
    assert fps_stamps(3, 25.0, 1000) == [1000, 40_001_000, 80_001_000]
    with pytest.raises(SourceError, match="> 0"):
        fps_stamps(3, 0.0)
    f = tmp_path / "times.txt"
    f.write_text("# stamps\n1403636579763555584\n1403636579813555456, x\n")
    assert read_stamps_file(f) == [1403636579763555584, 1403636579813555456]
    f.write_text("timestamp\n1.5\n1.55 0 0\n")  # a header, seconds (TUM)
    assert read_stamps_file(f) == [1_500_000_000, 1_550_000_000]
    f.write_text("2\n1\n")
    with pytest.raises(SourceError, match="increase"):
        read_stamps_file(f)
    f.write_text("1\nnot-a-stamp\n")
    with pytest.raises(SourceError, match=":2: 'not-a-stamp'"):
        read_stamps_file(f)


def _folder(tmp_path, names):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, name in enumerate(names):
        write_png(folder / name, np.full((8, 8), 40 * i, np.uint8))
    return folder


def test_image_folder_stamps(tmp_path, caplog):
    folder = _folder(tmp_path, ["0000.png", "0001.png", "0002.png", "0010.png"])
    src = ImageFolderSource(folder, fps=10)  # integer names: --fps still rules
    assert src.stamps == [0, 100_000_000, 200_000_000, 300_000_000]
    assert [p.name for p in src.files][-1] == "0010.png"
    with caplog.at_level(logging.WARNING):
        src = ImageFolderSource(folder, stamps_from_names=True)
    assert src.stamps == [0, 1, 2, 10] and "frame numbers" in caplog.text
    assert ImageFolderSource(folder, stamps_ns=[5, 6, 7, 8]).stamps == [5, 6, 7, 8]
    with pytest.raises(SourceError, match="one stamp per image"):
        ImageFolderSource(folder, stamps_ns=[5, 6])
    with pytest.raises(SourceError, match="one way"):
        ImageFolderSource(folder, fps=10, stamps_from_names=True)


def test_publish_cli_images_honours_fps_and_takes_k(linked, tmp_path):
    folder = _folder(tmp_path, ["0000.png", "0001.png", "0002.png"])
    a, _, ep = linked
    col = Collector()
    sub = a.declare_subscriber("vipose/imgs/**", col)
    r = run_cli("publish_cli", "imgs", "--images", str(folder), "--fps", "20", "--connect", ep,
                "--speed", "0", "--wait-subscribers", "10", "--info-period", "0", "--json",
                "--K", "500", "501", "4", "4", "--size", "8", "8", "--D", "-0.28", "0.07", "0",
                "0", "0")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["frames"] == 3 and out["camera_info"]
    wait_for(lambda: len(col.of("camera/image")) == 3, what="the frames")
    sub.undeclare()
    assert [m.stamp_ns for m, _ in col.of("camera/image")] == [0, 50_000_000, 100_000_000]
    (info, _), = col.of("camera/info")
    assert info.distortion_model == "plumb_bob" and info.K[1, 1] == 501.0
    bad = run_cli("publish_cli", "imgs", "--images", str(folder), "--K", "1", "1", "1", "1")
    assert bad.returncode == 2 and "--size W H" in bad.stderr
    bad = run_cli("publish_cli", "imgs", "--images", str(folder), "--fps", "5",
                  "--stamps-from-names")
    assert bad.returncode == 2 and "one way" in bad.stderr


def test_publish_cli_applies_kalibr_timeshift_to_imu_stamps(linked, tmp_path):
    folder = _folder(tmp_path, ["a.png", "b.png"])
    chain = tmp_path / "camchain.yaml"
    chain.write_text(CAMCHAIN.replace("[752, 480]", "[8, 8]"))
    imu = tmp_path / "imu.csv"
    stamps = [1_000_000_000 + i * 5_000_000 for i in range(30)]
    imu.write_text("".join(f"{t},0,0,0,0,0,9.81\n" for t in stamps))
    a, _, ep = linked
    col = Collector()
    sub = a.declare_subscriber("vipose/ts/imu", col)
    r = run_cli("publish_cli", "ts", "--images", str(folder), "--fps", "10", "--start-ns",
                "1000000000", "--imu-csv", str(imu), "--camera-info", str(chain),
                "--connect", ep, "--speed", "0", "--wait-subscribers", "10", "--info-period",
                "0", "-q")
    assert r.returncode == 0, r.stderr
    wait_for(lambda: sum(len(m) for m, _ in col.of("imu")) >= 10, what="IMU samples")
    sub.undeclare()
    got = np.concatenate([m.stamp_ns for m, _ in col.of("imu")])
    # t_cam = t_imu - 0.0125 s: the file's first sample lands 12.5 ms earlier
    assert int(got[0]) == stamps[0] - 12_500_000
    assert set(np.diff(got).tolist()) == {5_000_000}


def test_publish_cli_ros2_refuses_k_naming_the_info_topic():
    bad = run_cli("publish_cli", "r", "--ros2", "--image-topic", "/cam", "--K", "1", "1", "1",
                  "1", "--size", "4", "4")
    assert bad.returncode == 2 and "--info-topic" in bad.stderr
