"""VIPose network: shapes, parameter counts, correlation, pose map, loss, training, checkpoints."""

import dataclasses
import json
import pathlib

import numpy as np
import pytest
import torch

from vipose.service.vision import geometry as g
from vipose.service.vision import network as net


@pytest.fixture(autouse=True)
def _one_thread():
    # Under CPU contention (other jobs on a 2-core box) two OpenMP threads
    # spin-wait on each other and a 15 ms training step can take seconds; one
    # thread keeps this file's run time predictable.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def tiny_config(**kw) -> net.NetConfig:
    """A few-thousand-parameter net with every part of the real one."""
    base = dict(
        preset="custom",
        in_h=64,
        in_w=80,
        visual_widths=(8, 8, 16, 4, 16, 16, 16, 16, 16, 16),
        max_disp=2,
        stride=1,
        imu_len=40,
        imu_channels=8,
        fc=32,
    )
    base.update(kw)
    return net.NetConfig(**base)


def images(cfg: net.NetConfig, b: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    shape = (b, 3, cfg.in_h, cfg.in_w)
    return (
        torch.randint(0, 256, shape, generator=gen).float(),
        torch.randint(0, 256, shape, generator=gen).float(),
    )


def raw_imu(cfg: net.NetConfig, b: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    imu = torch.randn(b, 6, cfg.imu_len, generator=gen)
    imu[:, 5] += 9.81  # resting accelerometer, z up (channels: gyro xyz, accel xyz)
    return imu


# --------------------------------------------------------------------------- config


def test_config_json_round_trip_and_validation():
    for cfg in (net.paper_config(), net.lite_config(), tiny_config()):
        d = json.loads(json.dumps(dataclasses.asdict(cfg)))
        assert net.NetConfig.from_dict(d) == cfg
        assert cfg.to_dict() == d
    with pytest.raises(ValueError, match="unknown"):
        net.NetConfig.from_dict({**net.paper_config().to_dict(), "bogus": 1})
    with pytest.raises(ValueError):
        net.NetConfig(max_disp=5, stride=2)
    with pytest.raises(ValueError):
        net.NetConfig(norm="group")
    with pytest.raises(ValueError):
        net.NetConfig(visual_widths=(1, 2, 3))


def test_paper_geometry_is_the_papers():
    cfg = net.paper_config()
    assert (cfg.in_h, cfg.in_w, cfg.imu_len, cfg.fc) == (240, 320, 200, 256)
    assert cfg.corr_channels == 441 and cfg.conv3_hw == (30, 40)
    assert cfg.visual_widths == (64, 128, 256, 32, 256, 512, 512, 512, 512, 1024)
    assert cfg.conv6_hw == (4, 5) and cfg.visual_dim == 1024 * 20
    assert cfg.inertial_len == 7 and cfg.inertial_dim == 512 * 7
    lite = net.lite_config()
    assert lite.preset == "lite" and lite.conv3_hw == (15, 20) and lite.corr_channels == 81


# --------------------------------------------------------------------------- shapes, counts


def _flowNetC_visual_params(w, corr, bn=True):
    c1, c2, c3, redir, c31, c4, c41, c5, c51, c6 = w
    convs = [
        (3, c1, 7),
        (c1, c2, 5),
        (c2, c3, 5),
        (c3, redir, 1),
        (corr + redir, c31, 3),
        (c31, c4, 3),
        (c4, c41, 3),
        (c41, c5, 3),
        (c5, c51, 3),
        (c51, c6, 3),
    ]
    # BN: weight + bias per channel; no conv bias. Without BN: conv bias.
    return sum(i * o * k * k + 2 * o if bn else i * o * k * k + o for i, o, k in convs)


def test_paper_parameter_counts():
    cfg = net.paper_config()
    model = net.VIPoseNet(cfg)
    counts = {
        n: net.count_parameters(getattr(model, n))
        for n in ("visual", "inertial", "head_visual", "head_fused")
    }
    assert counts["visual"] == _flowNetC_visual_params(cfg.visual_widths, 441) == 15_115_136
    assert counts["inertial"] == 3_846_144  # RoNIN ResNet-18 1D, 64 base channels
    head_visual = 20480 * 256 + 256 + 256 * 256 + 256 + 2 * (256 * 3 + 3)
    head_fused = head_visual + 3584 * 256
    assert (counts["head_visual"], counts["head_fused"]) == (head_visual, head_fused)
    assert net.count_parameters(model) == sum(counts.values()) == 30_499_724
    # The "19.4 M" measured earlier for paper-size visual + ResNet-18 + head matches the two
    # conv trunks (18.96 M) plus a small head on pooled features (its count did
    # not change with input size); the paper's flattened features add 5-6 M per head.
    trunks = counts["visual"] + counts["inertial"]
    assert abs(trunks - 19.4e6) / 19.4e6 < 0.05
    unnorm = net.VisualBranch(net.paper_config(norm="none"))
    assert net.count_parameters(unnorm) == _flowNetC_visual_params(cfg.visual_widths, 441, False)


def test_lite_parameter_counts_and_shapes():
    cfg = net.lite_config()
    model = net.VIPoseNet(cfg).eval()
    assert net.count_parameters(model.visual) == _flowNetC_visual_params(cfg.visual_widths, 81)
    assert net.count_parameters(model) < 4_000_000
    img_t, img_r = images(cfg, 2)
    with torch.inference_mode():
        assert model.visual(img_t, img_r).shape == (2, cfg.visual_dim)
        assert model.inertial(raw_imu(cfg, 2)).shape == (2, cfg.inertial_dim)
        assert model(img_t, img_r).shape == (2, 6)
        assert model(img_t, img_r, raw_imu(cfg, 2)).shape == (2, 6)


def test_paper_forward_shapes():
    cfg = net.paper_config()
    model = net.VIPoseNet(cfg).eval()
    img_t, img_r = images(cfg, 1)
    with torch.inference_mode():
        assert model.visual(img_t, img_r).shape == (1, 20480)
        out = model(img_t, img_r, raw_imu(cfg, 1))
    assert out.shape == (1, 6) and torch.isfinite(out).all()


@pytest.mark.parametrize("k", [1, 31, 32, 33, 200])
def test_inertial_length_formula(k):
    cfg = tiny_config(imu_len=k)
    branch = net.InertialBranch(cfg).eval()
    with torch.inference_mode():
        assert branch(torch.zeros(1, 6, k)).shape == (1, cfg.inertial_dim)


@pytest.mark.parametrize("hw", [(64, 80), (65, 97), (120, 160), (100, 130)])
def test_visual_size_formula(hw):
    cfg = tiny_config(in_h=hw[0], in_w=hw[1])
    branch = net.VisualBranch(cfg).eval()
    img_t, img_r = images(cfg, 1)
    with torch.inference_mode():
        assert branch(img_t, img_r).shape == (1, cfg.visual_dim)


# --------------------------------------------------------------------------- forward


def test_forward_modes_units_and_shape_checks():
    cfg = tiny_config()
    torch.manual_seed(0)
    model = net.VIPoseNet(cfg).eval()
    img_t, img_r = images(cfg, 3)
    imu = raw_imu(cfg, 3)
    with torch.inference_mode():
        vis = model(img_t, img_r)
        fused = model(img_t, img_r, imu)
        feat = model.visual(img_t, img_r)
        raw_vis = model.head_visual(feat)
        raw_fused = model.head_fused(torch.cat([feat, model.inertial(imu)], 1))
    assert torch.isfinite(vis).all() and torch.isfinite(fused).all()
    assert not torch.allclose(vis, fused)
    scale = torch.tensor([cfg.t_scale] * 3 + [cfg.w_scale] * 3)
    torch.testing.assert_close(vis, raw_vis * scale)
    torch.testing.assert_close(fused, raw_fused * scale)
    # Same weights, doubled scales: outputs in metres/radians double.
    big = net.VIPoseNet(dataclasses.replace(cfg, t_scale=0.04, w_scale=0.34)).eval()
    big.load_state_dict(model.state_dict())
    with torch.inference_mode():
        torch.testing.assert_close(big(img_t, img_r, imu), 2 * fused)
    with pytest.raises(ValueError, match="images"):
        model(img_t[:, :, :-1], img_r[:, :, :-1])
    with pytest.raises(ValueError, match="imu"):
        model(img_t, img_r, imu[:, :, :-1])


def test_imu_normalisation_uses_config():
    cfg = tiny_config()
    mean, std = net.imu_stats(raw_imu(cfg, 8))
    assert abs(mean[5] - 9.81) < 0.1 and all(0.8 < s < 1.2 for s in std)
    cfg2 = dataclasses.replace(cfg, imu_mean=mean, imu_std=std)
    branch = net.InertialBranch(cfg2)
    torch.testing.assert_close(branch.imu_mean.flatten(), torch.tensor(mean, dtype=torch.float32))
    # An offset in the raw data that the stats absorb leaves the features unchanged.
    torch.manual_seed(0)
    a = net.InertialBranch(cfg).eval()
    shifted = dataclasses.replace(cfg, imu_mean=(1.0, 2.0, 3.0, 0.5, 0.0, 9.31))
    b = net.InertialBranch(shifted).eval()
    b.load_state_dict(a.state_dict())
    imu = raw_imu(cfg, 2)
    offset = torch.tensor([1.0, 2.0, 3.0, 0.5, 0.0, -0.5]).view(1, 6, 1)
    with torch.inference_mode():
        torch.testing.assert_close(a(imu), b(imu + offset), atol=1e-5, rtol=1e-5)


def test_fold_batchnorm_same_outputs():
    cfg = tiny_config()
    torch.manual_seed(0)
    model = net.VIPoseNet(cfg).eval()
    _randomise_bn(model)
    folded = net.fold_batchnorm(model)
    assert not any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in folded.modules())
    assert any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in model.modules())
    img_t, img_r = images(cfg, 2)
    imu = raw_imu(cfg, 2)
    with torch.inference_mode():
        for arg in (None, imu):
            torch.testing.assert_close(
                folded(img_t, img_r, arg), model(img_t, img_r, arg), atol=1e-6, rtol=1e-4
            )
    with pytest.raises(ValueError, match="fold"):
        net.save_checkpoint("unused.pt", folded)


# --------------------------------------------------------------------------- correlation


@pytest.mark.parametrize(
    "b,c,h,w,max_disp,stride",
    [(2, 5, 6, 7, 2, 1), (1, 3, 9, 5, 4, 2), (2, 4, 4, 11, 3, 3), (1, 2, 5, 5, 0, 1)],
)
def test_fast_correlation_matches_reference(b, c, h, w, max_disp, stride):
    gen = torch.Generator().manual_seed(h * w + c)
    f1 = torch.randn(b, c, h, w, dtype=torch.float64, generator=gen, requires_grad=True)
    f2 = torch.randn(b, c, h, w, dtype=torch.float64, generator=gen, requires_grad=True)
    fast = net.correlation(f1, f2, max_disp, stride)
    ref = net.correlation_reference(f1, f2, max_disp, stride)
    d = 2 * (max_disp // stride) + 1
    assert fast.shape == ref.shape == (b, d * d, h, w)
    torch.testing.assert_close(fast, ref, atol=1e-12, rtol=0)
    upstream = torch.randn(fast.shape, dtype=torch.float64, generator=gen)
    g_fast = torch.autograd.grad(fast, (f1, f2), upstream)
    g_ref = torch.autograd.grad(ref, (f1, f2), upstream)
    for a, r in zip(g_fast, g_ref, strict=True):
        torch.testing.assert_close(a, r, atol=1e-12, rtol=0)


def test_correlation_definition_by_hand():
    # One channel, f2 is a delta at (2, 3): displacement (dy, dx) at p sees it when p + d = (2, 3).
    f1 = torch.ones(1, 1, 4, 5, dtype=torch.float64)
    f2 = torch.zeros(1, 1, 4, 5, dtype=torch.float64)
    f2[0, 0, 2, 3] = 1.0
    out = net.correlation(f1, f2, max_disp=1, stride=1)
    for iy, dy in enumerate((-1, 0, 1)):
        for ix, dx in enumerate((-1, 0, 1)):
            m = out[0, iy * 3 + ix]
            assert m.sum() == 1.0 and m[2 - dy, 3 - dx] == 1.0


def test_fast_correlation_gradcheck():
    gen = torch.Generator().manual_seed(3)
    f1 = torch.randn(1, 2, 3, 4, dtype=torch.float64, generator=gen, requires_grad=True)
    f2 = torch.randn(1, 2, 3, 4, dtype=torch.float64, generator=gen, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: net.correlation(a, b, 2, 1), (f1, f2), atol=1e-6)


# --------------------------------------------------------------------------- pose map, loss


def test_pseudo_exp_torch_matches_geometry():
    rng = np.random.default_rng(0)
    v = rng.normal(0.0, 1.0, size=(64, 6))
    v[:8, 3:] *= 1e-9  # tiny angles (Taylor branch)
    v[8:16, 3:] *= 1e-4
    v[16, 3:] = 0.0
    v[17, 3:] = [np.pi - 1e-6, 0.0, 0.0]
    T = net.pseudo_exp_torch(torch.from_numpy(v)).numpy()
    for i in range(len(v)):
        np.testing.assert_allclose(T[i], g.pseudo_exp(v[i]), atol=1e-12, rtol=0)
    # float32 and finite gradients at w = 0.
    v32 = torch.zeros(2, 6, requires_grad=True)
    net.pseudo_exp_torch(v32).sum().backward()
    assert torch.isfinite(v32.grad).all()


def test_pose_loss_values_and_parts():
    cfg = net.lite_config()
    target = torch.tensor([[0.01, -0.02, 0.03, 0.1, 0.0, -0.1]] * 4)
    loss, parts = net.pose_loss(target.clone(), target, cfg)
    assert loss.item() == 0.0
    pred = target.clone()
    pred[:, 0] += cfg.t_scale  # one t_scale of translation error
    pred[:, 3] += 0.5 * cfg.w_scale
    pred[:, 4] += 0.5 * cfg.w_scale  # |dw| = w_scale / sqrt(2)
    loss, parts = net.pose_loss(pred, target, cfg)
    assert loss.item() == pytest.approx(1.0 + 2**-0.5)
    assert parts["t"].item() == pytest.approx(1.0)
    assert parts["t_m"].item() == pytest.approx(cfg.t_scale)
    assert parts["w_rad"].item() == pytest.approx(cfg.w_scale * 2**-0.5)
    p = target.clone().requires_grad_(True)
    net.pose_loss(p, target, cfg)[0].backward()
    assert torch.isfinite(p.grad).all()


# --------------------------------------------------------------------------- training


def test_a_few_dozen_steps_lower_the_loss():
    cfg = tiny_config()
    torch.manual_seed(0)
    model = net.VIPoseNet(cfg).train()
    img_t, img_r = images(cfg, 8, seed=1)
    imu = raw_imu(cfg, 8, seed=1)
    target = torch.from_numpy(g.sample_relative(np.random.default_rng(0), 8)).float()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = {}
    for mode in ("visual", "fused"):
        hist = []
        for _ in range(40):
            pred = model(img_t, img_r, imu if mode == "fused" else None)
            loss, _ = net.pose_loss(pred, target, cfg)
            opt.zero_grad()
            loss.backward()
            opt.step()
            hist.append(loss.item())
        losses[mode] = hist
        assert all(np.isfinite(hist))
        assert np.mean(hist[-5:]) < 0.7 * np.mean(hist[:3]), hist
    grads = [p.grad for p in model.inertial.parameters()]
    assert all(gr is not None and torch.isfinite(gr).all() for gr in grads)


# --------------------------------------------------------------------------- checkpoints


def _randomise_bn(model: torch.nn.Module) -> None:
    gen = torch.Generator().manual_seed(5)
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.running_mean.normal_(0, 0.1, generator=gen)
            m.running_var.uniform_(0.5, 1.5, generator=gen)


def test_checkpoint_round_trip_fp32_and_fp16(tmp_path):
    cfg = dataclasses.replace(tiny_config(), imu_mean=(0.1, 0.2, 9.7, 0.0, 0.01, 0.0))
    torch.manual_seed(0)
    model = net.VIPoseNet(cfg).eval()
    _randomise_bn(model)
    img_t, img_r = images(cfg, 2)
    imu = raw_imu(cfg, 2)
    with torch.inference_mode():
        ref = model(img_t, img_r, imu)
    meta = {
        "object_mesh_hash": "sha256:abc",
        "stage": 2,
        "metrics": {"add_auc": 61.5},
        "training_command": "vipose-train --stage 2",
    }
    p32, p16 = tmp_path / "m32.pt", tmp_path / "m16.pt"
    net.save_checkpoint(p32, model, meta)
    net.save_checkpoint(p16, model, meta, dtype=torch.float16)
    assert p16.stat().st_size < 0.7 * p32.stat().st_size
    for path, tol in ((p32, 0.0), (p16, 5e-3)):
        loaded, m = net.load_checkpoint(path)
        assert not loaded.training and loaded.cfg == cfg
        assert all(
            t.dtype == torch.float32 for t in loaded.state_dict().values() if t.is_floating_point()
        )
        assert m["object_mesh_hash"] == "sha256:abc" and m["stage"] == 2
        assert m["metrics"] == {"add_auc": 61.5} and m["preset"] == "custom"
        assert m["input_hw"] == [cfg.in_h, cfg.in_w] and m["imu_mean"][2] == 9.7
        assert m["storage_dtype"] == ("float16" if path == p16 else "float32")
        assert "code_version" in m and m["training_command"].startswith("vipose-train")
        with torch.inference_mode():
            out = loaded(img_t, img_r, imu)
        torch.testing.assert_close(out, ref, atol=tol * float(ref.abs().max()) + 1e-7, rtol=tol)
    _, m = net.load_checkpoint(p32)
    json.dumps(m)
    assert net.save_checkpoint(tmp_path / "g.pt", model)["object_mesh_hash"] == "generic"


def test_checkpoint_mismatch_refused(tmp_path):
    cfg = tiny_config()
    path = tmp_path / "m.pt"
    net.save_checkpoint(path, net.VIPoseNet(cfg), {"stage": 1})
    raw = torch.load(path, weights_only=True)
    meta = json.loads(raw["meta"])
    meta["config"]["fc"] = 48  # the file's tensors are for fc=32
    raw["meta"] = json.dumps(meta)
    bad = tmp_path / "bad.pt"
    torch.save(raw, bad)
    with pytest.raises(net.CheckpointError, match="shape mismatch"):
        net.load_checkpoint(bad)
    raw = torch.load(path, weights_only=True)
    del raw["state_dict"]["head_fused.fc_w.bias"]
    torch.save(raw, bad)
    with pytest.raises(net.CheckpointError, match="missing"):
        net.load_checkpoint(bad)
    torch.save({"state_dict": {}}, bad)
    with pytest.raises(net.CheckpointError, match="not a"):
        net.load_checkpoint(bad)
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(net.CheckpointError):
        net.load_checkpoint(bad)
    bad.write_bytes(b"junk")  # short junk made torch.load raise struct.error
    with pytest.raises(net.CheckpointError):
        net.load_checkpoint(bad)
    with pytest.raises(ValueError, match="JSON"):
        net.save_checkpoint(path, net.VIPoseNet(cfg), {"metrics": object()})


class _Evil:
    """Unpickling this touches a marker file: proof that code would have run."""

    marker: pathlib.Path

    def __init__(self, marker: pathlib.Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (pathlib.Path.touch, (self.marker,))


def test_malicious_pickle_refused(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    good = tmp_path / "good.pt"
    net.save_checkpoint(good, net.VIPoseNet(tiny_config()))
    raw = torch.load(good, weights_only=True)
    raw["payload"] = _Evil(marker)
    torch.save(raw, path)
    with pytest.raises(net.CheckpointError, match="refused"):
        net.load_checkpoint(path)
    assert not marker.exists()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_forward_matches_cpu(tmp_path):
    cfg = tiny_config()
    model = net.VIPoseNet(cfg).eval()
    img_t, img_r = images(cfg, 2)
    imu = raw_imu(cfg, 2)
    with torch.inference_mode():
        ref = model(img_t, img_r, imu)
        out = model.cuda()(img_t.cuda(), img_r.cuda(), imu.cuda()).cpu()
    torch.testing.assert_close(out, ref, atol=1e-4, rtol=1e-3)
    path = tmp_path / "m.pt"
    net.save_checkpoint(path, model)
    loaded, _ = net.load_checkpoint(path, map_location="cuda")
    assert next(loaded.parameters()).is_cuda


# --------------------------------------------------------------------------- visibility head


def test_a_visibility_head_adds_a_column_and_changes_no_pose(tmp_path):
    cfg = tiny_config()
    torch.manual_seed(0)
    model = net.VIPoseNet(cfg).eval()
    with_head = net.add_visibility_head(model).eval()
    assert with_head.cfg.visibility_head and not model.cfg.visibility_head
    assert net.add_visibility_head(with_head) is with_head
    img_t, img_r = images(cfg, 3)
    imu = raw_imu(cfg, 3)
    with torch.inference_mode():
        for arg in (None, imu):
            plain, out = model(img_t, img_r, arg), with_head(img_t, img_r, arg)
            assert plain.shape == (3, 6) and out.shape == (3, 7)
            torch.testing.assert_close(out[:, :6], plain)
            assert torch.all((out[:, 6] > 0) & (out[:, 6] < 1))  # a probability
    pose, vis = net.split_visibility(out.numpy())
    assert pose.shape == (3, 6) and vis.shape == (3,)
    assert net.split_visibility(plain.numpy())[1] is None
    with pytest.raises(ValueError, match=r"\(B, 6\) or \(B, 7\)"):
        net.split_visibility(np.zeros((3, 5)))
    # the head survives a checkpoint; a config without the field loads without it
    net.save_checkpoint(tmp_path / "v.pt", with_head)
    back, meta = net.load_checkpoint(tmp_path / "v.pt")
    assert back.cfg.visibility_head and meta["config"]["visibility_head"] is True
    with torch.inference_mode():
        torch.testing.assert_close(back(img_t, img_r, None), with_head(img_t, img_r, None))
    d = cfg.to_dict()
    d.pop("visibility_head")
    assert net.NetConfig.from_dict(d).visibility_head is False  # older weights
    folded = net.fold_batchnorm(with_head)
    with torch.inference_mode():
        torch.testing.assert_close(folded(img_t, img_r, None), with_head(img_t, img_r, None),
                                   atol=1e-5, rtol=1e-4)
