"""Training pairs: synthetic (rendered into the crop) and from recordings (with IMU)."""

from __future__ import annotations

import numpy as np
import pytest

from vipose.datagen.models import builtin_model
from vipose.datagen.sequences import load_sequences
from vipose.datagen.synth import SynthConfig, synthesize
from vipose.replay.recording import RecordingReader
from vipose.service.vision.camera import CropBox, crop_image, crop_intrinsics, project_points
from vipose.service.vision.geometry import apply_relative, pose_distance, relative_label
from vipose.service.vision.imu_window import gravity_aligned, imu_window
from vipose.training.pairs import DEFAULT_INTRINSICS, PairSampler, augment
from vipose.training.recorded_pairs import RecordedPairs, within

pytestmark = pytest.mark.render

HW = (120, 160)



@pytest.fixture(scope="module")
def models():
    return [builtin_model("sugar_box"), builtin_model("tomato_soup_can")]


@pytest.fixture(scope="module")
def batch(models, renderer):
    return PairSampler(models, out_hw=HW, seed=5, renderer=renderer).sample_batch(12)


def _centroid(mask: np.ndarray) -> np.ndarray:
    v, u = np.nonzero(mask)
    return np.array([u.mean(), v.mean()])


# ------------------------------------------------------------------ synthetic pairs


def test_batch_shapes_and_dtypes(batch):
    n, (h, w) = 12, HW
    assert batch["img_t"].shape == (n, h, w, 3) and batch["img_t"].dtype == np.uint8
    assert batch["img_r"].shape == (n, h, w, 3) and batch["img_r"].dtype == np.uint8
    assert batch["label"].shape == (n, 6) and batch["label"].dtype == np.float32
    assert batch["T_cur"].shape == batch["T_prev"].shape == (n, 4, 4)
    assert set(batch["model_index"]) <= {0, 1}
    vf = batch["visible_fraction"]
    assert np.all((vf >= 0) & (vf <= 1)) and np.median(vf) > 0.5
    assert "imu" not in batch


def test_labels_are_the_relative_pose(batch):
    for T_prev, T_cur, label in zip(batch["T_prev"], batch["T_cur"], batch["label"], strict=True):
        np.testing.assert_allclose(relative_label(T_prev, T_cur), label, atol=1e-6)
        rot, trans = pose_distance(apply_relative(T_prev, label), T_cur)
        assert rot < 1e-6 and trans < 1e-6
        assert 0.3 < T_cur[2, 3] < 1.5  # in front of the camera, at the sampled distance
    # the paper's perturbation: 2 cm per axis, 10 deg per Euler angle
    t, w = batch["label"][:, :3], batch["label"][:, 3:]
    assert 0.005 < np.abs(t).mean() < 0.04 and 0.03 < np.linalg.norm(w, axis=1).mean() < 0.6


def test_reference_render_is_centred_and_matches_the_pose(batch, models):
    h, w = HW
    for i in range(len(batch["label"])):
        mask = batch["img_r"][i].max(axis=2) > 0
        assert mask.mean() > 0.1  # the object fills a good part of the 1.4x box
        c = _centroid(mask)
        assert abs(c[0] - w / 2) < 0.2 * w and abs(c[1] - h / 2) < 0.2 * h
        # the object's centre at T_prev projects to the crop centre (the box's centre)
        K = crop_intrinsics(DEFAULT_INTRINSICS, _box(batch, i, models), w, h).K
        uv = project_points(K, batch["T_prev"][i], models[batch["model_index"][i]].centre)[0]
        np.testing.assert_allclose(uv, [w / 2 - 0.5, h / 2 - 0.5], atol=1e-6)


def _box(batch, i, models) -> CropBox:
    from vipose.service.vision.camera import enlarged_box

    m = models[batch["model_index"][i]]
    return enlarged_box(DEFAULT_INTRINSICS, batch["T_prev"][i], m.bbox_corners, m.centre)


def test_object_appears_in_current_image_where_its_pose_says(models, renderer):
    # black backgrounds, no clutter, no augmentation: what is not black is the object
    s = PairSampler(models, out_hw=HW, seed=11, renderer=renderer, max_distractors=0,
                    occluder_prob=0.0, augment=False, n_textures=1)
    s.textures = [np.zeros_like(s.textures[0])]
    h, w = HW
    for _ in range(6):
        p = s.sample()
        mask = p.img_t.max(axis=2) > 20
        assert mask.mean() > 0.05 and p.visible_fraction == 1.0
        K = crop_intrinsics(DEFAULT_INTRINSICS, p.box, w, h).K
        model = models[p.model_index]
        uv = project_points(K, p.T_cur, model.centre)[0]
        # the silhouette's centroid is near the projected centre at T_cur, and
        # near the crop centre (the motion is small)
        assert np.linalg.norm(_centroid(mask) - uv) < 0.15 * w
        assert np.linalg.norm(_centroid(mask) - [w / 2, h / 2]) < 0.35 * w


def test_deterministic_for_a_seed(models, renderer):
    a = PairSampler(models, out_hw=HW, seed=21, renderer=renderer).sample_batch(3)
    b = PairSampler(models, out_hw=HW, seed=21, renderer=renderer).sample_batch(3)
    c = PairSampler(models, out_hw=HW, seed=22, renderer=renderer).sample_batch(3)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert not np.array_equal(a["label"], c["label"])


def test_perturbation_mixture_scales_the_labels(models, renderer):
    """A mixture of a tiny and a large scale gives labels of both sizes; a bad
    mixture is refused."""
    s = PairSampler(models, out_hw=HW, seed=3, renderer=renderer, max_distractors=0,
                    perturb_mix=((0.5, 0.01), (0.5, 1.0)))
    rot = np.degrees(np.linalg.norm(s.sample_batch(16)["label"][:, 3:], axis=1))
    assert (rot < 1.0).sum() >= 3 and (rot > 3.0).sum() >= 3  # 0.17 deg and 17 deg typical
    with pytest.raises(ValueError):
        PairSampler(models, out_hw=HW, renderer=renderer, perturb_mix=((0.5, 1.0),))
    with pytest.raises(ValueError):
        PairSampler(models, out_hw=HW, renderer=renderer, perturb_mix=((1.0, 0.0),))


def test_outside_the_camera_image_is_black(models, renderer):
    s = PairSampler(models, out_hw=HW, seed=0, renderer=renderer)
    img = np.full((120, 160, 3), 200, np.uint8)
    # a window whose left 40 % lies left of the image
    box = CropBox(u=0.1 * 200 - 0.5, v=240.0, w=200.0, h=150.0)
    s._black_outside_image(img, box)
    assert not img[:, :60].any() and img[:, 70:].min() == 200
    crop = crop_image(np.full((480, 640, 3), 200, np.uint8), box, 160, 120)
    assert not crop[:, :60].any() and crop[:, 70:].min() == 200


def test_augment_changes_the_image_keeps_shape_and_is_seeded():
    rng = np.random.default_rng(0)
    img = (rng.random((120, 160, 3)) * 255).astype(np.uint8)
    out = augment(img, np.random.default_rng(1))
    assert out.shape == img.shape and out.dtype == np.uint8
    assert np.abs(out.astype(int) - img).mean() > 1.0
    np.testing.assert_array_equal(out, augment(img, np.random.default_rng(1)))
    assert not np.array_equal(out, augment(img, np.random.default_rng(2)))
    # a mid-grey image stays mid-grey on average (shifts, not a colour cast)
    grey = np.full((60, 80, 3), 128, np.uint8)
    means = [augment(grey, np.random.default_rng(k)).mean() for k in range(20)]
    assert 100 < np.mean(means) < 156


# ------------------------------------------------------------------ recorded pairs


@pytest.fixture(scope="module")
def tiny_recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "tiny.mcap"
    synthesize(SynthConfig(seconds=0.4, objects=("sugar_box", "tomato_soup_can")), path)
    return path


@pytest.fixture(scope="module")
def recorded_gt(tiny_recording):
    """Frame stamps, per object GT poses and visible fractions, IMU arrays."""
    gt: dict[str, dict[int, tuple[np.ndarray, float]]] = {}
    stamps, imu = [], []
    with RecordingReader(tiny_recording) as r:
        for m in r.messages():
            if m.type_name == "GroundTruth":
                g = m.decode()
                gt.setdefault(g.object, {})[g.stamp_ns] = (g.matrix(), g.visible_fraction)
            elif m.type_name == "CameraImage":
                stamps.append(m.decode().stamp_ns)
            elif m.type_name == "ImuBatch":
                imu.append(m.decode())
    st = np.concatenate([b.stamp_ns for b in imu])
    six = gravity_aligned(np.concatenate([b.accel for b in imu]),
                          np.concatenate([b.gyro for b in imu]),
                          np.concatenate([b.orientation for b in imu]))
    return sorted(stamps), gt, st, six


def test_recorded_pairs_are_the_ground_truth_motion(tiny_recording, recorded_gt, renderer):
    stamps, gt, imu_st, imu_six = recorded_gt
    rp = RecordedPairs(load_sequences([tiny_recording]), out_hw=HW, perturb=0.0, seed=1,
                       renderer=renderer)
    assert [m.name for m in rp.models] == ["sugar_box", "tomato_soup_can"]
    pairs = list(rp.iter_sequential())
    assert len(pairs) == len(rp) > 0
    for p in pairs:
        assert p.imu.shape == (6, 200) and p.imu.dtype == np.float32
        assert p.img_t.shape == p.img_r.shape == (*HW, 3)
        obj = rp.models[p.model_index].name
        t = stamps.index(p.stamp_ns)
        assert t > 0
        T_prev, vis_prev = gt[obj][stamps[t - 1]]
        T_cur, vis_cur = gt[obj][p.stamp_ns]
        assert vis_prev > 0.1 and p.visible_fraction == pytest.approx(vis_cur)
        np.testing.assert_allclose(p.T_prev, T_prev, atol=1e-12)
        np.testing.assert_allclose(p.T_cur, T_cur, atol=1e-12)
        np.testing.assert_allclose(p.label, relative_label(T_prev, T_cur), atol=1e-6)
        # the window ends at the frame, from the samples up to it (causal)
        n = int(np.searchsorted(imu_st, p.stamp_ns, side="right"))
        ref, info = imu_window(imu_st[:n], imu_six[:n], p.stamp_ns)
        np.testing.assert_array_equal(p.imu, ref)
        assert info.n_filled <= 1  # only the ms between the last sample and the frame
        assert abs(float(p.imu[5].mean()) - 9.81) < 0.3  # gravity on +z
        # the reference render is centred in the crop
        mask = p.img_r.max(axis=2) > 0
        assert mask.mean() > 0.05
        assert np.linalg.norm(_centroid(mask) - [HW[1] / 2, HW[0] / 2]) < 0.2 * HW[1]
    # each frame t > 0 gives one pair per object (both visible in this scene)
    assert {rp.models[p.model_index].name for p in pairs} == {"sugar_box", "tomato_soup_can"}
    # validation iteration repeats exactly
    again = list(rp.iter_sequential())
    for a, b in zip(pairs[:4], again[:4], strict=False):
        np.testing.assert_array_equal(a.img_t, b.img_t)
        np.testing.assert_array_equal(a.img_r, b.img_r)


def test_recorded_pairs_crop_the_real_frame(tiny_recording, renderer):
    import cv2

    rp = RecordedPairs(load_sequences([tiny_recording]), out_hw=HW, perturb=0.0,
                       renderer=renderer, objects=["sugar_box"])
    assert [m.name for m in rp.models] == ["sugar_box"]
    p = next(rp.iter_sequential())
    with RecordingReader(tiny_recording) as r:
        img = next(m.decode() for m in r.messages(["vipose/rig0/camera/image"])
                   if m.decode().stamp_ns == p.stamp_ns)
    frame = cv2.cvtColor(cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR),
                         cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(p.img_t, crop_image(frame, p.box, HW[1], HW[0]))


def test_recorded_pairs_perturbed_and_sampled(tiny_recording, renderer):
    rp = RecordedPairs(load_sequences([tiny_recording]), out_hw=HW, perturb=1.0, seed=3,
                       renderer=renderer)
    b = rp.sample_batch(6)
    assert b["imu"].shape == (6, 6, 200) and b["imu"].dtype == np.float32
    assert b["label"].shape == (6, 6) and b["img_t"].shape == (6, *HW, 3)
    for T_prev, T_cur, label in zip(b["T_prev"], b["T_cur"], b["label"], strict=True):
        rot, trans = pose_distance(apply_relative(T_prev, label), T_cur)
        assert rot < 1e-6 and trans < 1e-6
    # perturbation moves T_prev off the ground truth by about 2 deg / 5 mm per axis,
    # and the label follows the perturbed pose
    truth = {(p.stamp_ns, p.model_index): p.T_prev for p in
             RecordedPairs(load_sequences([tiny_recording]), out_hw=HW, perturb=0.0,
                           renderer=renderer).iter_sequential()}
    offs = []
    for p in rp.iter_sequential():
        np.testing.assert_allclose(p.label, relative_label(p.T_prev, p.T_cur), atol=1e-6)
        offs.append(pose_distance(p.T_prev, truth[(p.stamp_ns, p.model_index)]))
    rot, trans = np.array(offs).T
    assert np.all(trans > 0) and 0.002 < np.median(trans) < 0.02
    assert np.deg2rad(0.5) < np.median(rot) < np.deg2rad(8)


def test_recorded_pairs_refuse_recording_paths(tiny_recording, renderer):
    """The vision core never imports the recordings package: a path (alone, in a
    list, or mixed with loaded sequences) is refused, naming load_sequences."""
    seqs = load_sequences([tiny_recording])
    for given in ([tiny_recording], [str(tiny_recording)], tiny_recording,
                  [*seqs, tiny_recording]):
        with pytest.raises(TypeError, match="load_sequences"):
            RecordedPairs(given, out_hw=HW, renderer=renderer)


def test_recorded_pairs_start_at_the_gyro_prior(tiny_recording, renderer):
    """With ``prior=True`` a pair starts where the tracker's gyro prior does: the
    previous pose's orientation turned by the recorded camera rotation, its
    position kept; the label goes from there to the ground truth."""
    seqs = load_sequences([tiny_recording])
    plain = list(RecordedPairs(seqs, out_hw=HW, perturb=0.0, renderer=renderer).iter_sequential())
    prior = list(RecordedPairs(seqs, out_hw=HW, perturb=0.0, renderer=renderer,
                               prior=True).iter_sequential())
    assert len(plain) == len(prior) > 0
    rot_plain, rot_prior = [], []
    for a, b in zip(plain, prior, strict=True):
        assert a.stamp_ns == b.stamp_ns and a.model_index == b.model_index
        np.testing.assert_allclose(b.T_prev[:3, 3], a.T_prev[:3, 3], atol=1e-12)
        np.testing.assert_allclose(b.label, relative_label(b.T_prev, b.T_cur), atol=1e-6)
        rot_plain.append(pose_distance(a.T_prev, a.T_cur)[0])
        rot_prior.append(pose_distance(b.T_prev, b.T_cur)[0])
    # the objects are static in the world: the gyro explains the orientation change
    assert np.median(rot_prior) < 0.2 * np.median(rot_plain)


def test_recorded_pairs_perturbation_mixture(tiny_recording, renderer):
    seqs = load_sequences([tiny_recording])
    with pytest.raises(ValueError, match="perturb_mix"):
        RecordedPairs(seqs, out_hw=HW, renderer=renderer, perturb_mix=((0.5, 1.0),))
    truth = {(p.stamp_ns, p.model_index): p.T_prev for p in
             RecordedPairs(seqs, out_hw=HW, perturb=0.0, renderer=renderer).iter_sequential()}

    def offsets(mix):
        rp = RecordedPairs(seqs, out_hw=HW, perturb=1.0, seed=4, renderer=renderer,
                           perturb_mix=mix)
        return np.array([pose_distance(p.T_prev, truth[(p.stamp_ns, p.model_index)])[1]
                         for p in rp.iter_sequential()])

    # a mixture scaled 3x moves the previous pose about 3x as far
    ratio = np.median(offsets(((1.0, 3.0),))) / np.median(offsets(((1.0, 1.0),)))
    assert 2.0 < ratio < 4.0


def test_within_bounds_rotation_and_translation():
    T = np.eye(4)
    S = np.eye(4)
    S[:3, 3] = [0.03, 0.0, 0.04]  # 5 cm away
    assert within(S, T, 0.1, 0.05) and not within(S, T, 0.1, 0.049)
    c, s = np.cos(0.3), np.sin(0.3)  # 0.3 rad about z
    S = np.eye(4)
    S[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    assert within(S, T, 0.301, 0.0) and not within(S, T, 0.299, 0.0)
    S[0, 3] = np.nan
    assert not within(S, T, 10.0, 10.0)


def test_recorded_pairs_start_from_rollouts_within_bounds(tiny_recording, renderer):
    """With rollouts, a pair starts from the tracker's estimate of the previous
    frame when it is close enough to the ground truth, and from the ground truth
    (here unperturbed) when it is not; the label always ends at the ground truth."""
    seqs = load_sequences([tiny_recording])
    seq = seqs[0]
    near, far = sorted(seq.gt)
    shift = np.eye(4)
    shift[0, 3] = 0.01
    rollouts = {f"{seq.name}/{near}": seq.gt[near] @ shift,  # 1 cm off in the object frame
                f"{seq.name}/{far}": seq.gt[far].copy()}
    rollouts[f"{seq.name}/{far}"][:, 2, 3] += 0.2  # 20 cm off: beyond rollout_max
    rp = RecordedPairs(seqs, out_hw=HW, perturb=0.0, renderer=renderer, rollouts=rollouts,
                       rollout_prob=1.0)
    names = {i: rp.object_names[i] for i in range(len(rp.object_names))}
    stamps = list(seq.frame_stamps)
    pairs = list(rp.iter_sequential())
    assert pairs and rp.rollout_pairs == sum(names[p.model_index] == near for p in pairs) > 0
    for p in pairs:
        t = stamps.index(p.stamp_ns)
        obj = names[p.model_index]
        want = rollouts[f"{seq.name}/{near}"][t - 1] if obj == near else seq.gt[far][t - 1]
        np.testing.assert_allclose(p.T_prev, want, atol=1e-9)
        np.testing.assert_allclose(p.label, relative_label(p.T_prev, p.T_cur), atol=1e-6)
    with pytest.raises(ValueError, match="shape"):
        RecordedPairs(seqs, out_hw=HW, renderer=renderer,
                      rollouts={f"{seq.name}/{near}": np.zeros((999, 4, 4))})  # too long
