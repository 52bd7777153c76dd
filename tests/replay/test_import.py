"""vipose-import: users' frames + intrinsics + meshes + poses (R|t, TUM, BOP) + optional IMU
into a vipose recording that load_sequence reads and vipose-eval scores."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import trimesh

from vipose.datagen.sequences import load_sequence
from vipose.protocol.poses import matrix_from_pose
from vipose.replay import importer as imp
from vipose.replay.import_cli import main as import_main

pytestmark = pytest.mark.timeout(120)

Q90Z = [0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)]


def _T(x, y, z, q=(0.0, 0.0, 0.0, 1.0)) -> np.ndarray:
    return matrix_from_pose(np.array([x, y, z], float), np.array(q, float))


# ---------------------------------------------------------------- pure parsers


def test_rt_lines_12_13_and_16_numbers(tmp_path):
    f = tmp_path / "p.txt"
    f.write_text("# R|t\n"
                 "1 0 0 0.1  0 1 0 0.2  0 0 1 0.5\n"
                 "7, 0,-1,0,0, 1,0,0,0, 0,0,1,600\n"  # frame index + 3x4, a CSV
                 "1 0 0 0 0 1 0 0 0 0 1 0.4 0 0 0 1\n")
    T = imp.read_rt_poses(f)
    np.testing.assert_allclose(T[0][:3, 3], [0.1, 0.2, 0.5])
    np.testing.assert_allclose(T[1][:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    assert T[1][2, 3] == 600 and T[2][2, 3] == 0.4
    assert imp.read_rt_poses(f, scale=0.001)[1][2, 3] == pytest.approx(0.6)
    f.write_text("1 0 0 0.1 0 1 0 0.2 0 0 1\n")
    with pytest.raises(imp.ImportInputError, match=":1: 11 numbers; expected 12"):
        imp.read_rt_poses(f)
    f.write_text("2 0 0 0 0 2 0 0 0 0 2 0.5\n")  # scaled: not a rotation
    with pytest.raises(imp.ImportInputError, match="not a rotation"):
        imp.read_rt_poses(f)


def test_units_and_rotation_checks():
    assert imp.rotation_problem(np.eye(3)) is None
    assert "reflection" in imp.rotation_problem(np.diag([1.0, 1.0, -1.0]))
    T = np.stack([_T(0, 0, 0.6), _T(0.1, 0, 0.8)])
    assert imp.translation_units_problem(T) is None
    T[:, :3, 3] *= 1000  # the same in millimetres
    assert "--pose-units mm" in imp.translation_units_problem(T)


def test_tum_and_stamp_matching(tmp_path):
    f = tmp_path / "gt.tum"
    f.write_text("# timestamp tx ty tz qx qy qz qw\n"
                 "1.000 0 0 0.5 0 0 0 1\n1.040 0 0 0.6 0 0 0.7071068 0.7071068\n")
    st, P = imp.read_tum(f)
    np.testing.assert_array_equal(st, [1_000_000_000, 1_040_000_000])
    np.testing.assert_allclose(P[1][:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-6)
    # frames at 0.99, 1.019, 1.021, 1.2 s; tolerance 20 ms
    idx = imp.match_stamps(np.array([990, 1019, 1021, 1200]) * 1_000_000, st, 20_000_000)
    np.testing.assert_array_equal(idx, [0, 0, 1, -1])
    f.write_text("1.0 0 0 0.5 0 0 0 2\n")
    with pytest.raises(imp.ImportInputError, match="qx qy qz qw"):
        imp.read_tum(f)


def _bop_scene(root, n=3):
    (root / "rgb").mkdir(parents=True)
    gt, cam, info = {}, {}, {}
    for i in range(n):
        _png(root / "rgb" / f"{i:06d}.png", i)
        gt[str(i)] = [{"obj_id": 5, "cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1],
                       "cam_t_m2c": [10.0 * i, 0, 500.0]}]
        cam[str(i)] = {"cam_K": [60.0, 0, 31.5, 0, 60.0, 23.5, 0, 0, 1], "depth_scale": 1.0}
        info[str(i)] = [{"visib_fract": 0.5 + 0.1 * i}]
    for name, doc in (("scene_gt", gt), ("scene_camera", cam), ("scene_gt_info", info)):
        (root / f"{name}.json").write_text(json.dumps(doc))
    return root


def test_bop_scene(tmp_path):
    root = _bop_scene(tmp_path / "000048")
    ids, T, vis, K = imp.read_bop_scene(root, [5])
    assert ids == [0, 1, 2] and K[0, 0] == 60.0
    np.testing.assert_allclose(T[5][:, :3, 3], [[0, 0, 0.5], [0.01, 0, 0.5], [0.02, 0, 0.5]])
    np.testing.assert_allclose(vis[5], [0.5, 0.6, 0.7])
    with pytest.raises(imp.ImportInputError, match=r"\[9\] not in scene_gt.json"):
        imp.read_bop_scene(root, [9])


# -------------------------------------------------------------------- the CLI


def _png(path, i, w=64, h=48):
    rng = np.random.default_rng(i)
    cv2.imwrite(str(path), rng.integers(0, 255, (h, w, 3), dtype=np.uint8))


def _user_data(tmp_path, n=4):
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(n):
        _png(frames / f"{i:04d}.png", i)
    mesh = tmp_path / "box_mm.stl"
    trimesh.creation.box(extents=(40.0, 30.0, 20.0)).export(mesh)  # millimetres
    poses = tmp_path / "poses.txt"
    poses.write_text("".join(" ".join(f"{v:.9g}" for v in _T(0.01 * i, 0, 0.5, Q90Z)[:3].ravel())
                             + "\n" for i in range(n)))
    return frames, mesh, poses


def test_import_images_rt_poses_and_imu(tmp_path, capsys):
    frames, mesh, poses = _user_data(tmp_path)
    imu = tmp_path / "imu.csv"
    imu.write_text("#timestamp [ns],wx,wy,wz,ax,ay,az\n" + "".join(
        f"{i * 5_000_000},0,0,0,0,0,9.81\n" for i in range(160, 240)))  # 0.8 .. 1.195 s
    out = tmp_path / "mine.mcap"
    common = ["--images", str(frames), "--fps", "20", "--start-ns", "1000000000",
              "--K", "60", "60", "31.5", "23.5", "--size", "64", "48",
              "--object", f"box={mesh}", "--poses", str(poses)]
    assert import_main([str(out), *common, "--mesh-scale", "0.001", "--imu-csv", str(imu),
                        "--quiet", "--json", "-"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary == {"frames": 4, "ground_truth": 4, "imu_samples": 80, "objects": ["box"]}
    seq = load_sequence(out)
    np.testing.assert_array_equal(seq.frame_stamps - 1_000_000_000,
                                  [0, 50_000_000, 100_000_000, 150_000_000])
    np.testing.assert_allclose(seq.gt["box"][3], _T(0.03, 0, 0.5, Q90Z), atol=1e-7)
    np.testing.assert_allclose(sorted(seq.models["box"].extent), [0.02, 0.03, 0.04], atol=1e-6)
    assert seq.intr.fx == 60.0 and len(seq.imu_stamps) == 80
    # without IMU: the recording loads with empty IMU arrays
    assert import_main([str(tmp_path / "noimu.mcap"), *common, "--mesh-scale", "0.001",
                        "--quiet"]) == 0
    seq = load_sequence(tmp_path / "noimu.mcap")
    assert seq.imu_stamps.shape == (0,) and seq.imu_gyro.shape == (0, 3)


@pytest.mark.parametrize("extra, says", [
    (["--mesh-scale", "1"], "--mesh-scale 0.001"),  # a mesh in mm taken as metres
    (["--mesh-scale", "0.001", "--pose-units", "m", "--K", "60", "60", "31.5", "23.5"],
     "--size W H"),
])
def test_import_errors_name_the_fix(tmp_path, capsys, extra, says):
    frames, mesh, poses = _user_data(tmp_path)
    argv = [str(tmp_path / "x.mcap"), "--images", str(frames), "--object", f"box={mesh}",
            "--poses", str(poses), "--quiet"]
    if "--K" not in extra:
        argv += ["--K", "60", "60", "31.5", "23.5", "--size", "64", "48"]
    assert import_main(argv + extra) == 2
    assert says in capsys.readouterr().err


def test_import_refuses_millimetre_poses_and_missing_inputs(tmp_path, capsys):
    frames, mesh, poses = _user_data(tmp_path)
    poses.write_text("".join(" ".join(f"{v:.9g}" for v in _T(10.0 * i, 0, 500.0)[:3].ravel())
                             + "\n" for i in range(4)))
    base = [str(tmp_path / "x.mcap"), "--images", str(frames), "--object", f"box={mesh}",
            "--mesh-scale", "0.001", "--quiet"]
    k = ["--K", "60", "60", "31.5", "23.5", "--size", "64", "48"]
    assert import_main(base + k + ["--poses", str(poses)]) == 2
    assert "--pose-units mm" in capsys.readouterr().err
    assert import_main(base + k + ["--poses", str(poses), "--pose-units", "mm"]) == 0
    assert import_main(base + ["--poses", str(poses), "--pose-units", "mm"]) == 2
    assert "no intrinsics" in capsys.readouterr().err
    assert import_main(base + k) == 2
    assert "no ground truth" in capsys.readouterr().err


def test_import_bop_scene(tmp_path):
    root = _bop_scene(tmp_path / "000048")
    mesh = tmp_path / "obj_000005.ply"
    trimesh.creation.box(extents=(40.0, 30.0, 20.0)).export(mesh)
    out = tmp_path / "bop.mcap"
    assert import_main([str(out), "--bop-scene", str(root), "--fps", "10", "--object",
                        f"5={mesh}", "--mesh-scale", "0.001", "--quiet"]) == 0
    seq = load_sequence(out)
    assert list(seq.gt) == ["obj_000005"] and seq.intr.cx == 31.5
    np.testing.assert_allclose(seq.visible["obj_000005"], [0.5, 0.6, 0.7])
    np.testing.assert_allclose(seq.gt["obj_000005"][2][:3, 3], [0.02, 0, 0.5])


@pytest.mark.render
def test_vipose_eval_scores_an_imported_recording_without_imu(tmp_path):
    from vipose.evaluation.eval_cli import main as eval_main

    frames, mesh, poses = _user_data(tmp_path, n=3)
    out = tmp_path / "mine.mcap"
    assert import_main([str(out), "--images", str(frames), "--fps", "20", "--K", "60", "60",
                        "31.5", "23.5", "--size", "64", "48", "--object", f"box={mesh}",
                        "--mesh-scale", "0.001", "--poses", str(poses), "--quiet"]) == 0
    res = tmp_path / "eval.json"
    assert eval_main([str(out), "--protocol", "tracking", "--methods", "visual", "--quiet",
                      "--json", str(res)]) == 0
    pooled = json.loads(res.read_text())["protocols"]["tracking"]["visual"]["pooled"]
    assert pooled["frames"] == 2 and 0 <= pooled["adds_auc"] <= 100


def test_a_recording_without_ground_truth_is_refused_naming_vipose_import(tmp_path):
    from vipose.clients.camera_info import camera_info_from_intrinsics
    from vipose.replay.recording import RecordingError

    info = camera_info_from_intrinsics((60, 60, 31.5, 23.5), (64, 48))
    out = tmp_path / "capture.mcap"
    imp.write_recording(out, [(i * 50_000_000, np.zeros((48, 64, 3), np.uint8))
                              for i in range(3)], info, [])
    with pytest.raises(RecordingError, match="no ground truth.*vipose-import"):
        load_sequence(out)


def test_import_a_video_with_its_own_frame_rate(tmp_path):
    _, mesh, poses = _user_data(tmp_path)
    clip = tmp_path / "clip.avi"
    vw = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    assert vw.isOpened()
    for i in range(4):
        vw.write(np.full((48, 64, 3), 50 * i, np.uint8))
    vw.release()
    out = tmp_path / "v.mcap"
    assert import_main([str(out), "--video", str(clip), "--K", "60", "60", "31.5", "23.5",
                        "--size", "64", "48", "--object", f"box={mesh}", "--mesh-scale",
                        "0.001", "--poses", str(poses), "--quiet"]) == 0
    seq = load_sequence(out)
    np.testing.assert_array_equal(seq.frame_stamps, [0, 100_000_000, 200_000_000, 300_000_000])
    assert import_main([str(tmp_path / "x.mcap"), "--video", str(clip), "--stamps-from-names",
                        "--K", "60", "60", "31.5", "23.5", "--size", "64", "48", "--object",
                        f"box={mesh}", "--poses", str(poses), "--quiet"]) == 2
