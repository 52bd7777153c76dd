"""Synthetic recordings: format, determinism, ground truth on the rendered objects,
occlusion levels, CLI."""

import cv2
import numpy as np
import pytest

from vipose.datagen.models import builtin_model
from vipose.datagen.synth import SynthConfig, synthesize
from vipose.datagen.synth_cli import main as synth_main
from vipose.objects.builtin import BUILTIN_OBJECTS, builtin_hash
from vipose.replay.recording import RecordingReader
from vipose.service.vision.camera import Intrinsics, project_points
from vipose.service.vision.meshes import load_mesh
from vipose.service.vision.renderer import Renderer

pytestmark = pytest.mark.render

SHORT = dict(seconds=0.4, occlusion="heavy", motion="aggressive", seed=3)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("synth") / "heavy.mcap"
    summary = synthesize(SynthConfig(**SHORT), path)
    return path, summary


def _decode_jpeg(data: bytes) -> np.ndarray:
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR),
                        cv2.COLOR_BGR2RGB)


def test_recording_content(recording):
    path, summary = recording
    assert summary.frames == 10 and summary.objects == list(BUILTIN_OBJECTS)
    with RecordingReader(path) as r:
        keys = r.keys
        assert keys["vipose/rig0/camera/image"] == "CameraImage"
        assert keys["vipose/rig0/camera/info"] == "CameraInfo"
        assert keys["vipose/rig0/imu"] == "ImuBatch"
        for o in BUILTIN_OBJECTS:
            assert keys[f"vipose/rig0/objects/{o}/gt"] == "GroundTruth"
        msgs = list(r.messages())
        imgs = [m for m in msgs if m.type_name == "CameraImage"]
        imu = [m.decode() for m in msgs if m.type_name == "ImuBatch"]
        assert len(imgs) == 10
        stamps = np.concatenate([b.stamp_ns for b in imu])
        assert np.all(np.diff(stamps) == 5_000_000)  # 200 Hz, nothing lost, in order
        # the IMU a frame needs is recorded before the frame, with a full 1 s window
        for m in imgs:
            before = stamps[stamps <= m.log_time_ns]
            sent_before = np.concatenate([b.stamp_ns for b, mm in zip(
                imu, [x for x in msgs if x.type_name == "ImuBatch"], strict=True)
                if mm.log_time_ns <= m.log_time_ns])
            assert len(before) >= 200 and sent_before[-1] == before[-1]
        info = msgs[0].decode()
        assert info.width == 640 and info.T_cam_imu is not None
        meta = r.metadata_json("vipose")
        assert meta["generator"] == "vipose-synth" and meta["config"]["seed"] == 3
        rig = r.metadata_json("rig/rig0")
        assert rig["imu_noise"]["gyro_noise_density"] == pytest.approx(1.6968e-4)
        att = r.attachments()
        assert set(att) == {f"objects/{o}.glb" for o in BUILTIN_OBJECTS}
        m = load_mesh(att["objects/cracker_box.glb"], file_type="glb")
        assert m.content_hash == builtin_hash("cracker_box")


def test_same_seed_same_recording(recording, tmp_path):
    path, _ = recording
    again = tmp_path / "again.mcap"
    synthesize(SynthConfig(**SHORT), again)
    with RecordingReader(path) as a, RecordingReader(again) as b:
        da = [(m.key, m.log_time_ns, m.data) for m in a.messages()]
        db = [(m.key, m.log_time_ns, m.data) for m in b.messages()]
    assert da == db


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum() + 1e-9))


def test_ground_truth_lands_on_the_rendered_objects(recording):
    """Each well-visible object, rendered alone at its ground-truth pose, matches
    the frame where it is drawn (normalised cross-correlation, robust to the
    lighting), and a pose 2 cm off matches clearly worse."""
    path, _ = recording
    with RecordingReader(path) as r, Renderer() as ren:
        info = next(r.messages(["vipose/rig0/camera/info"])).decode()
        intr = Intrinsics.from_K(info.K, info.width, info.height)
        frames = {m.log_time_ns: m.decode() for m in r.messages(["vipose/rig0/camera/image"])}
        checked = 0
        for m in r.messages([f"vipose/rig0/objects/{o}/gt" for o in BUILTIN_OBJECTS]):
            gt = m.decode()
            if gt.visible_fraction < 0.98 or gt.stamp_ns not in frames:
                continue
            img = _decode_jpeg(frames[gt.stamp_ns].data).astype(np.float32).mean(axis=2)
            model = builtin_model(gt.object)
            T = gt.matrix()
            res = ren.render([(model, T)], intr.K, intr.width, intr.height)
            mask = res.masks[0]
            if mask.sum() < 400:
                continue
            ren_g = res.rgb.astype(np.float32).mean(axis=2)
            good = _ncc(img[mask], ren_g[mask])
            T_off = T.copy()
            T_off[:3, 3] += [0.02, 0.0, 0.0]
            off = ren.render([(model, T_off)], intr.K, intr.width, intr.height)
            bad = _ncc(img[off.masks[0]], off.rgb.astype(np.float32).mean(axis=2)[off.masks[0]])
            assert good > 0.6, (gt.object, good)
            assert good > bad + 0.15, (gt.object, good, bad)
            # the silhouette (grown by 1 px: surface points on the outline round
            # either way) covers the projected model points
            near = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            uv = np.round(project_points(intr.K, T, model.points)).astype(int)
            inside = (uv[:, 0] >= 0) & (uv[:, 0] < 640) & (uv[:, 1] >= 0) & (uv[:, 1] < 480)
            assert near[uv[inside, 1], uv[inside, 0]].mean() > 0.995
            checked += 1
        assert checked >= 5


def test_heavy_occlusion_hides_more(tmp_path):
    vis = {}
    for occ in ("none", "heavy"):
        fr = []
        for seed in (0, 1):
            s = synthesize(SynthConfig(seconds=0.4, occlusion=occ, seed=seed), tmp_path / "o.mcap")
            fr.append(np.mean(list(s.mean_visible_fraction.values())))
        vis[occ] = float(np.mean(fr))
    assert vis["none"] > 0.9
    assert vis["heavy"] < vis["none"] - 0.1, vis


def test_cli(tmp_path, capsys):
    out = tmp_path / "c.mcap"
    assert synth_main(["--out", str(out), "--seconds", "0.2", "--objects", "sugar_box",
                       "--quiet", "--json", "-"]) == 0
    assert '"frames": 5' in capsys.readouterr().out
    with RecordingReader(out) as r:
        assert r.attachments().keys() == {"objects/sugar_box.glb"}
    assert synth_main(["--out", str(out), "--objects", "no_such_thing"]) == 2
    assert synth_main(["--out", str(out), "--rig", "bad/rig"]) == 2
    with pytest.raises(SystemExit):
        synth_main(["--help"])


def test_cli_foxglove_views_on_the_live_view_topics(tmp_path):
    from mcap.reader import make_reader

    out = tmp_path / "f.mcap"
    assert synth_main(["--out", str(out), "--seconds", "0.2", "--objects", "sugar_box",
                       "--quiet", "--foxglove"]) == 0
    with open(out, "rb") as fh:
        reader = make_reader(fh)
        s = reader.get_summary()
        views = {ch.topic: s.schemas[ch.schema_id].name for ch in s.channels.values()
                 if ch.metadata.get("vipose_view") == "foxglove"}
        counts = {s.channels[c].topic: n for c, n in s.statistics.channel_message_counts.items()}
    assert views == {"/rig0/image": "foxglove.CompressedImage",
                     "/rig0/calibration": "foxglove.CameraCalibration",
                     "/rig0/sugar_box/gt": "foxglove.PoseInFrame"}
    assert counts["/rig0/image"] == counts["vipose/rig0/camera/image"] == 5
    assert counts["/rig0/sugar_box/gt"] == 5
    with RecordingReader(out) as r:  # to the vipose reader the views are foreign channels
        assert all(m.key.startswith("vipose/") == bool(m.type_name) for m in r.messages())


def test_mesh_objects_are_named_after_the_file_or_an_id(tmp_path):
    """Two scans that share a file name (as YCB's textured_simple.obj do) get the ids
    the user gives them with ID=PATH; without one, the stem (made unique)."""
    import trimesh

    from vipose.datagen.synth import resolve_objects

    for d in ("a", "b"):
        (tmp_path / d).mkdir()
        trimesh.creation.box((0.1, 0.05, 0.03)).export(tmp_path / d / "scan.ply")
    a, b = str(tmp_path / "a" / "scan.ply"), str(tmp_path / "b" / "scan.ply")
    assert [o.id for o in resolve_objects([f"mug={a}", f"jar={b}"])] == ["mug", "jar"]
    assert [o.id for o in resolve_objects([a, b])] == ["scan", "scan_2"]
    with pytest.raises(ValueError):
        resolve_objects([f"mug={tmp_path / 'missing.ply'}"])  # not a file: not an ID=PATH
