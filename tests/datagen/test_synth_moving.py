"""Held objects in synthetic recordings (``SynthConfig.moving``): they move in the
world while the others stay put, the ground truth and the frames follow them, the
IMU stays the rig's, and without them nothing changes."""

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vipose.datagen.layout import layout_objects
from vipose.datagen.models import builtin_model
from vipose.datagen.synth import SynthConfig, resolve_objects, synthesize
from vipose.datagen.synth_cli import main as synth_main
from vipose.datagen.trajectory import HELD_PROFILES, random_object_trajectory
from vipose.objects.builtin import BUILTIN_OBJECTS
from vipose.replay.recording import RecordingReader
from vipose.service.vision.camera import Intrinsics
from vipose.service.vision.renderer import Renderer

pytestmark = pytest.mark.render

OBJECTS = ("sugar_box", "tomato_soup_can", "mustard_bottle")
TINY = dict(objects=OBJECTS, seconds=0.4, seed=9, motion="aggressive", occlusion="none")


def _read(path):
    """Per object the (N,4,4) T_co and visible fractions by frame; the IMU; the
    camera info; the ``vipose`` metadata; the frames by stamp."""
    with RecordingReader(path) as r:
        gt: dict[str, list] = {o: [] for o in OBJECTS}
        vis: dict[str, list] = {o: [] for o in OBJECTS}
        stamps: dict[str, list] = {o: [] for o in OBJECTS}
        imu = []
        frames = {}
        info = None
        for m in r.messages():
            msg = m.decode()
            if m.type_name == "GroundTruth":
                gt[msg.object].append(msg.matrix())
                vis[msg.object].append(msg.visible_fraction)
                stamps[msg.object].append(msg.stamp_ns)
            elif m.type_name == "ImuBatch":
                imu.append(msg)
            elif m.type_name == "CameraImage":
                frames[msg.stamp_ns] = msg
            elif m.type_name == "CameraInfo":
                info = msg
        meta = r.metadata_json("vipose")
    assert all(s == stamps[OBJECTS[0]] for s in stamps.values())
    return ({o: np.array(v) for o, v in gt.items()}, vis, np.array(stamps[OBJECTS[0]]), imu,
            info, meta, frames)


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    d = tmp_path_factory.mktemp("held")
    out = {}
    for n in (0, 1):
        summary = synthesize(SynthConfig(**TINY, moving=n), d / f"m{n}.mcap")
        out[n] = (summary, *_read(d / f"m{n}.mcap"))
    return out


def _relative(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """Pose of b in a's frame per frame: inv(T_ca) T_cb = T_wa^-1 T_wb (the camera
    drops out), constant over time when neither moves in the world."""
    return np.linalg.inv(T_a) @ T_b


def _motion(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and rotation (rad) of each pose from the first."""
    d = np.linalg.inv(T[0]) @ T
    return (np.linalg.norm(d[:, :3, 3], axis=-1),
            Rotation.from_matrix(d[:, :3, :3]).magnitude())


def test_without_held_objects_every_object_stays_put_in_the_world(recordings):
    summary, gt, *_, meta, _ = recordings[0]
    assert summary.moving == [] and summary.frames == 10
    for a, b in ((0, 1), (0, 2), (1, 2)):
        dt, dr = _motion(_relative(gt[OBJECTS[a]], gt[OBJECTS[b]]))
        assert dt.max() < 1e-6 and dr.max() < 1e-6
    # the metadata is what it was before `moving` existed
    assert "moving" not in meta and "moving" not in meta["config"]


def test_a_held_object_moves_in_the_world_and_the_others_do_not(recordings):
    summary, gt, vis, *_, meta, _ = recordings[1]
    held, s1, s2 = OBJECTS
    assert summary.moving == [held]
    assert meta["moving"] == [held] and meta["config"]["moving"] == 1
    dt, dr = _motion(_relative(gt[s1], gt[s2]))
    assert dt.max() < 1e-6 and dr.max() < 1e-6
    # the held object's motion relative to a static one is its motion in the world
    dt, dr = _motion(_relative(gt[s1], gt[held]))
    assert dt.max() > 0.003 or dr.max() > np.radians(1.0), (dt.max(), dr.max())
    rel = _relative(gt[s1], gt[held])
    step = np.linalg.inv(rel[:-1]) @ rel[1:]  # per frame, 40 ms
    assert np.linalg.norm(step[:, :3, 3], axis=-1).max() < 0.3 * 0.04  # < 0.3 m/s
    assert Rotation.from_matrix(step[:, :3, :3]).magnitude().max() < 2.0 * 0.04  # < 2 rad/s
    assert np.mean(vis[held]) > 0.3  # in view


def test_the_imu_is_the_rigs_and_does_not_see_the_held_object(recordings):
    """The gyro, integrated between frames, gives the camera's rotation as the
    static objects' ground truth shows it, not what the held object's shows."""
    _, gt, _, stamps, imu, info, _, _ = recordings[1]
    t = np.concatenate([b.stamp_ns for b in imu])
    w = np.concatenate([b.gyro for b in imu])
    R_cb = info.T_cam_imu[:3, :3]
    err = {o: [] for o in OBJECTS}
    for k in range(len(stamps) - 1):
        sel = (t >= stamps[k]) & (t < stamps[k + 1])
        R_b = Rotation.identity()
        for wi in w[sel]:
            R_b = R_b * Rotation.from_rotvec(wi * 0.005)
        R_c = Rotation.from_matrix(R_cb) * R_b * Rotation.from_matrix(R_cb.T)  # c_k -> c_k+1
        for o in OBJECTS:
            R_gt = Rotation.from_matrix(gt[o][k][:3, :3] @ gt[o][k + 1][:3, :3].T)
            err[o].append((R_c.inv() * R_gt).magnitude())
    static = max(max(err[o]) for o in OBJECTS[1:])
    assert static < np.radians(0.3), np.degrees(static)
    assert np.mean(err[OBJECTS[0]]) > 3 * np.mean(err[OBJECTS[1]]), err


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum() + 1e-9))


def test_frames_draw_the_held_object_at_its_ground_truth(recordings):
    """The held object rendered alone at its ground-truth pose matches the frame;
    at its first frame's pose (where it is not any more) it matches worse."""
    _, gt, vis, stamps, _, info, _, frames = recordings[1]
    held = OBJECTS[0]
    intr = Intrinsics.from_K(info.K, info.width, info.height)
    model = builtin_model(held)
    checked = 0
    with Renderer() as ren:
        for k in (len(stamps) // 2, len(stamps) - 1):
            if vis[held][k] < 0.9:
                continue
            img = cv2.imdecode(np.frombuffer(frames[int(stamps[k])].data, np.uint8),
                               cv2.IMREAD_GRAYSCALE).astype(np.float32)
            scores = []
            for T in (gt[held][k], gt[OBJECTS[1]][k] @ np.linalg.inv(gt[OBJECTS[1]][0])
                      @ gt[held][0]):  # at its first pose in the world
                res = ren.render([(model, T)], intr.K, intr.width, intr.height)
                m = res.masks[0]
                scores.append(_ncc(img[m], res.rgb.astype(np.float32).mean(axis=2)[m]))
            dt, _ = _motion(_relative(gt[OBJECTS[1]], gt[held])[[0, k]])
            assert scores[0] > 0.6, scores
            if dt[1] > 0.01:
                assert scores[0] > scores[1] + 0.1, scores
            checked += 1
    assert checked >= 1


@pytest.mark.parametrize("motion", ["calm", "aggressive"])
def test_held_trajectories_lift_clear_and_move_at_a_hands_pace(motion):
    """Over 10 s: never below the table nor inside the objects it is held over,
    travel and turn and speeds as the profile says, deterministic for a seed."""
    objs = resolve_objects(BUILTIN_OBJECTS)
    ext = [np.asarray(o.model.extent, float) for o in objs]
    t = np.arange(0.0, 10.0, 0.01)
    speeds, rates, turns = [], [], []
    for seed in range(6):
        pl = layout_objects(np.random.default_rng([seed, 1]), ext, "medium")
        others = [(pl.T_wo[j], ext[j]) for j in range(1, len(ext))]
        T, again = (random_object_trajectory(np.random.default_rng([seed, 8, 0]), pl.T_wo[0],
                                             ext[0], motion, 10.0, others, max_shift=0.1
                                             ).poses(t) for _ in range(2))
        assert np.array_equal(T, again)
        assert np.allclose(T[:, :3, :3] @ T[:, :3, :3].transpose(0, 2, 1), np.eye(3))
        corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T * ext[0] / 2
        pts = np.einsum("nij,kj->nki", T[:, :3, :3], corners) + T[:, None, :3, 3]
        assert pts[..., 2].min() > 0.005  # above the table top
        for T_j, e_j in others:  # never inside another object's box
            local = np.einsum("ji,nkj->nki", T_j[:3, :3], pts - T_j[:3, 3])
            inside = np.all(np.abs(local) < e_j / 2, axis=-1)
            assert not inside.any()
        v = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=-1) / 0.01
        R = Rotation.from_matrix(T[:, :3, :3])
        speeds.append(v.max())
        rates.append((R[1:] * R[:-1].inv()).magnitude().max() / 0.01)
        turns.append((R * R[0].inv()).magnitude().max())
        assert 0.03 < np.ptp(T[:, :3, 3], axis=0).max() < 0.25  # a few cm to ~20 cm
    prof = HELD_PROFILES[motion]
    lo, hi = {"calm": ((0.015, 0.08), (0.08, 0.6)),
              "aggressive": ((0.05, 0.25), (0.3, 1.5))}[motion]
    assert lo[0] < np.median(speeds) < lo[1], (prof, speeds)
    assert hi[0] < np.median(rates) < hi[1], (prof, rates)
    assert np.radians(10) < max(turns) < np.radians(70), np.degrees(turns)


def test_moving_is_checked_and_on_the_cli(tmp_path, capsys):
    with pytest.raises(ValueError, match="moving"):
        synthesize(SynthConfig(objects=("sugar_box",), moving=2), tmp_path / "x.mcap")
    out = tmp_path / "c.mcap"
    assert synth_main(["--out", str(out), "--seconds", "0.2", "--objects", "sugar_box",
                       "--moving", "3", "--quiet"]) == 2
    assert synth_main(["--out", str(out), "--seconds", "0.2", "--objects", "sugar_box",
                       "--moving", "1", "--quiet", "--json", "-"]) == 0
    assert '"moving": [\n    "sugar_box"\n  ]' in capsys.readouterr().out.replace("\r", "")
    with RecordingReader(out) as r:
        assert r.metadata_json("vipose")["moving"] == ["sugar_box"]
