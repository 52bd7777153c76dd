"""Network micro-benchmark: parameters, forward and training-step times.

For each preset (paper, lite): parameter counts per submodule; forward time at
each ``--batch`` size, visual-only (``imu=None``, stage 1 / baseline) and fused
(visual + inertial), each also on the :func:`fold_batchnorm` inference
copy (``_bnfold``); one SGD training step (fused, ``--train-batch``); the
correlation layer alone, fast form vs the reference loop. On CUDA too when a
device is present (``--device auto``).

Times are medians (with the 10th percentile) of ``--reps`` runs after
``--warmup`` runs, under ``torch.inference_mode()`` for forwards. The 1-minute
load average is recorded before and after: on a shared 2-core machine other
jobs can slow 2-thread torch down by 10x or more (OpenMP threads spin-waiting
on each other), so a run under load is not a measurement of the network.

``--profile`` adds a torch.profiler breakdown of a fused batch-1 forward, in
float32 and in bfloat16 (autocast), per preset: the top ops by self time.

``--predictor`` times the tracker's own forward (numpy in, traced) in float32
and bfloat16, with channels-last and contiguous weights, interleaved.
``--runtimes`` times it in float32 under each installed ``models.runtime``
(torch, onnxruntime), visual and fused heads, interleaved.

Compute: the fused batch-1 forward's floating-point operations (counted by
``torch.utils.flop_counter``, 2 per multiply-add) and the rate the BN-folded
forward achieves, against a large matrix product's rate (``gemm``, float32 and
bfloat16) on the same device and threads: how far the network is from the
machine's roofline.

Usage: ``vipose-bench-network [--json OUT] [--threads 2] [--batch 1 5] [--profile]
[--predictor] [--runtimes]``
(or ``python -m vipose.bench.network``).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch

from vipose.protocol.cli_args import add_json_option, write_json
from vipose.service.vision.network import (
    NetConfig,
    VIPoseNet,
    correlation,
    correlation_reference,
    count_parameters,
    fold_batchnorm,
    lite_config,
    paper_config,
    pose_loss,
)

_PRESETS: dict[str, Callable[[], NetConfig]] = {"paper": paper_config, "lite": lite_config}


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_call(
    fn: Callable[[], object], device: torch.device, reps: int, warmup: int
) -> dict[str, float]:
    """Median, 10th percentile and min of ``fn``'s wall time, in milliseconds."""
    for _ in range(warmup):
        fn()
    _sync(device)
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        ts.append((time.perf_counter() - t0) * 1e3)
    ts.sort()
    return {
        "median_ms": round(statistics.median(ts), 3),
        "p10_ms": round(ts[len(ts) // 10], 3),
        "min_ms": round(ts[0], 3),
        "reps": reps,
    }


def forward_flops(model: VIPoseNet, cfg: NetConfig, device: torch.device) -> int:
    """Floating-point operations of one fused batch-1 forward (2 per multiply-add:
    convolutions, matrix products; elementwise ops are not counted)."""
    from torch.utils.flop_counter import FlopCounterMode

    img_t, img_r, imu, _ = _inputs(cfg, 1, device)
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        model(img_t, img_r, imu)
    return int(counter.get_total_flops())


def gemm_size(seconds_per_product: Callable[[int], float], n_min: int = 256,
              n_max: int = 2048, budget_s: float = 0.05) -> int:
    """The matrix size to time: doubled from ``n_min`` while one n^3 product takes
    under ``budget_s`` seconds, at most ``n_max``.

    Where a dtype is emulated (bfloat16 without native support runs ~40x slower
    than float32) a fixed large size would take minutes; this keeps the timing
    short on every CPU and still large enough to reach the dense rate where the
    dtype is fast."""
    if not 0 < n_min <= n_max:
        raise ValueError(f"need 0 < n_min <= n_max, got {n_min}, {n_max}")
    n = n_min
    while n * 2 <= n_max and seconds_per_product(n) < budget_s:
        n *= 2
    return n


def gemm_gflops(device: torch.device, dtype: torch.dtype, n_max: int = 2048, reps: int = 5
                ) -> dict[str, float]:
    """GFLOP/s of an n x n x n matrix product (n from :func:`gemm_size`, at most
    ``n_max``): the rate dense compute reaches here. Returns ``{"gflops", "n"}``."""
    def once(n: int) -> float:
        a = torch.randn(n, n, device=device).to(dtype)
        b = torch.randn(n, n, device=device).to(dtype)
        a @ b  # warm-up: kernel selection, first-touch allocation
        _sync(device)
        t0 = time.perf_counter()
        a @ b
        _sync(device)
        return time.perf_counter() - t0

    n = gemm_size(once, n_max=n_max)
    a = torch.randn(n, n, device=device).to(dtype)
    b = torch.randn(n, n, device=device).to(dtype)
    r = time_call(lambda: a @ b, device, reps, 1)
    return {"gflops": round(2 * n**3 / (r["median_ms"] * 1e-3) / 1e9, 1), "n": n}


def _inputs(cfg: NetConfig, b: int, device: torch.device) -> tuple[torch.Tensor, ...]:
    gen = torch.Generator().manual_seed(b)
    img_t = torch.randint(0, 256, (b, 3, cfg.in_h, cfg.in_w), generator=gen).float()
    img_r = torch.randint(0, 256, (b, 3, cfg.in_h, cfg.in_w), generator=gen).float()
    imu = torch.randn(b, 6, cfg.imu_len, generator=gen)
    imu[:, 2] += 9.81
    target = torch.randn(b, 6, generator=gen) * torch.tensor([0.02] * 3 + [0.17] * 3)
    return tuple(x.to(device) for x in (img_t, img_r, imu, target))


def bench_preset(
    name: str,
    device: torch.device,
    batches: Sequence[int],
    reps: int,
    warmup: int,
    train_batch: int,
    train_reps: int,
) -> dict[str, Any]:
    """Everything measured for one preset on one device."""
    cfg = _PRESETS[name]()
    torch.manual_seed(0)
    model = VIPoseNet(cfg).to(device).eval()
    out: dict[str, Any] = {
        "preset": name,
        "device": str(device),
        "input_hw": [cfg.in_h, cfg.in_w],
        "corr_channels": cfg.corr_channels,
        "params": {
            "total": count_parameters(model),
            **{
                n: count_parameters(getattr(model, n))
                for n in ("visual", "inertial", "head_visual", "head_fused")
            },
        },
        "forward": {},
    }
    folded = fold_batchnorm(model)
    out["fused_b1_gflop"] = round(forward_flops(folded, cfg, device) / 1e9, 3)
    for b in batches:
        img_t, img_r, imu, _ = _inputs(cfg, b, device)
        with torch.inference_mode():
            for mode, arg in (("visual", None), ("fused", imu)):
                r = time_call(lambda a=arg, x=img_t, y=img_r: model(x, y, a), device, reps, warmup)
                r["per_pair_ms"] = round(r["median_ms"] / b, 3)
                out["forward"][f"{mode}_b{b}"] = r
                r = time_call(lambda a=arg, x=img_t, y=img_r: folded(x, y, a), device, reps, warmup)
                r["per_pair_ms"] = round(r["median_ms"] / b, 3)
                out["forward"][f"{mode}_b{b}_bnfold"] = r
            out["forward"][f"inertial_b{b}"] = time_call(
                lambda u=imu: model.inertial(u), device, reps, warmup
            )
        fused = out["forward"][f"fused_b{b}_bnfold"]
        fused["gflops"] = round(out["fused_b1_gflop"] * b / (fused["median_ms"] * 1e-3), 1)
    if train_reps > 0:
        model.train()
        img_t, img_r, imu, target = _inputs(cfg, train_batch, device)
        opt = torch.optim.SGD(model.parameters(), lr=1e-3, momentum=0.9)

        def step() -> None:
            loss, _ = pose_loss(model(img_t, img_r, imu), target, cfg)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        r = time_call(step, device, train_reps, min(2, warmup))
        r["batch"] = train_batch
        out["train_step_fused"] = r
    h, w = cfg.conv3_hw
    c = cfg.visual_widths[2]
    f1 = torch.randn(1, c, h, w, device=device)
    f2 = torch.randn(1, c, h, w, device=device)
    with torch.inference_mode():
        out["correlation_b1"] = {
            "shape": [c, h, w],
            "fast": time_call(
                lambda: correlation(f1, f2, cfg.max_disp, cfg.stride), device, reps, warmup
            ),
            "reference_loop": time_call(
                lambda: correlation_reference(f1, f2, cfg.max_disp, cfg.stride),
                device,
                max(3, reps // 4),
                1,
            ),
        }
    return out


def profile_forward(name: str, device: torch.device, precision: str, reps: int = 10,
                    top: int = 12) -> list[dict[str, Any]]:
    """Where a fused batch-1 forward of the BN-folded inference model spends its time:
    torch.profiler over ``reps`` forwards, ops grouped by name and input shapes
    (which names the layer: a conv's input shape is its place in the net), the
    ``top`` by self time, in ms per forward. ``precision``: float32 or bfloat16,
    the eager module of :class:`~vipose.service.vision.refiner.NetworkPredictor`."""
    from torch.profiler import ProfilerActivity, profile

    from vipose.service.vision.refiner import NetworkPredictor

    cfg = _PRESETS[name]()
    torch.manual_seed(0)
    module = NetworkPredictor(fold_batchnorm(VIPoseNet(cfg).eval()), device=device,
                              trace=False, precision=precision).module
    img_t, img_r, imu, _ = _inputs(cfg, 1, device)

    def fwd() -> object:
        return module(img_t, img_r, imu)

    with torch.inference_mode():
        for _ in range(3):
            fwd()
        _sync(device)
        with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
            for _ in range(reps):
                fwd()
            _sync(device)
    rows = sorted(prof.key_averages(group_by_input_shape=True),
                  key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in rows) / reps / 1e3
    out = [{"op": e.key, "input_shapes": str(e.input_shapes)[:80],
            "self_ms": round(e.self_cpu_time_total / reps / 1e3, 3),
            "share": round(e.self_cpu_time_total / reps / 1e3 / total, 3)} for e in rows[:top]]
    return [{"op": "(all ops)", "input_shapes": "", "self_ms": round(total, 3), "share": 1.0},
            *out]


def bench_predictor(name: str, device: torch.device, batches: Sequence[int], reps: int,
                    warmup: int) -> dict[str, dict[str, float]]:
    """The tracker's forward (:class:`~vipose.service.vision.refiner.NetworkPredictor`:
    numpy crops in, BN folded, traced) in float32 and bfloat16, each with the
    weights channels-last (what it uses) and contiguous (before that change),
    interleaved rep by rep so that a change in the machine's speed hits all four
    alike. Median ms per forward, fused head, per batch size."""
    import numpy as np

    from vipose.service.vision.refiner import NetworkPredictor

    cfg = _PRESETS[name]()
    out: dict[str, dict[str, float]] = {}
    for b in batches:
        rng = np.random.default_rng(b)
        img = rng.integers(0, 256, (b, cfg.in_h, cfg.in_w, 3), dtype=np.uint8)
        ren = rng.integers(0, 256, (b, cfg.in_h, cfg.in_w, 3), dtype=np.uint8)
        imu = rng.standard_normal((b, 6, cfg.imu_len)).astype(np.float32)
        preds = {}
        for precision in ("float32", "bfloat16"):
            for layout in ("contiguous", "channels_last"):
                torch.manual_seed(0)
                p = NetworkPredictor(fold_batchnorm(VIPoseNet(cfg).eval()), device=device,
                                     precision=precision)
                if layout == "contiguous":
                    p.model.to(memory_format=torch.contiguous_format)
                p.prepare()
                for _ in range(warmup):
                    p(img, ren, imu)
                preds[f"{precision}/{layout}"] = p
        times: dict[str, list[float]] = {k: [] for k in preds}
        for _ in range(reps):
            for k, p in preds.items():
                t0 = time.perf_counter()
                p(img, ren, imu)
                _sync(device)
                times[k].append((time.perf_counter() - t0) * 1e3)
        out[f"b{b}"] = {k: round(statistics.median(v), 3) for k, v in times.items()}
    return out


def bench_runtimes(name: str, batches: Sequence[int], reps: int, warmup: int
                   ) -> dict[str, dict[str, float]]:
    """The tracker's forward (numpy crops in, BN folded, float32) under each runtime
    of ``models.runtime`` that is installed (torch traced, onnxruntime), visual and
    fused head, interleaved rep by rep. Median ms per forward, per batch size (the
    fused rows share one IMU window, as a rig's objects do), wall time and, as
    ``cpu/...``, the calling thread's CPU time (1 thread: both runtimes compute on
    it), which a machine shared with other jobs inflates less than the wall time."""
    import numpy as np

    from vipose.service.vision.refiner import NetworkPredictor
    from vipose.service.vision.runtime import RUNTIMES

    cfg = _PRESETS[name]()
    torch.manual_seed(0)
    model = fold_batchnorm(VIPoseNet(cfg).eval())
    preds = {}
    for head, use_imu in (("visual", False), ("fused", True)):
        for rt in RUNTIMES:
            p = NetworkPredictor(model, use_imu=use_imu, runtime=rt)
            p.prepare()
            if p.runtime == rt:  # not a fallback
                preds[f"{head}/{rt}"] = p
    out: dict[str, dict[str, float]] = {}
    for b in batches:
        rng = np.random.default_rng(b)
        img = rng.integers(0, 256, (b, cfg.in_h, cfg.in_w, 3), dtype=np.uint8)
        ren = rng.integers(0, 256, (b, cfg.in_h, cfg.in_w, 3), dtype=np.uint8)
        imu = rng.standard_normal((1, 6, cfg.imu_len)).astype(np.float32)
        for p in preds.values():
            for _ in range(warmup):
                p(img, ren, imu)
        times: dict[str, list[float]] = {k: [] for k in preds}
        cpu: dict[str, list[float]] = {k: [] for k in preds}
        for _ in range(reps):
            for k, p in preds.items():
                c0, t0 = time.thread_time(), time.perf_counter()
                p(img, ren, imu)
                times[k].append((time.perf_counter() - t0) * 1e3)
                cpu[k].append((time.thread_time() - c0) * 1e3)
        out[f"b{b}"] = {k: round(statistics.median(v), 3) for k, v in times.items()}
        out[f"b{b}"].update({f"cpu/{k}": round(statistics.median(v), 3) for k, v in cpu.items()})
    return out


def _print_profile(name: str, precision: str, rows: list[dict[str, Any]]) -> None:
    print(f"\n== profile: {name}, {precision}, fused forward, batch 1 (self time per forward)")
    for r in rows:
        print(f"{r['self_ms']:8.2f} ms {100 * r['share']:5.1f} %  {r['op']:<28} "
              f"{r['input_shapes']}")


def _print_result(r: dict[str, Any]) -> None:
    p = r["params"]
    print(
        f"\n== {r['preset']} on {r['device']}: input {r['input_hw'][0]}x{r['input_hw'][1]}, "
        f"correlation {r['corr_channels']} ch"
    )
    print(
        f"params total {p['total']:,} = visual {p['visual']:,} + inertial {p['inertial']:,}"
        f" + head_visual {p['head_visual']:,} + head_fused {p['head_fused']:,}"
    )
    print(f"fused forward, batch 1: {r['fused_b1_gflop']:.2f} GFLOP")
    print(f"{'forward':<20}{'median ms':>11}{'p10 ms':>9}{'per pair':>10}{'GFLOP/s':>9}")
    for k, v in r["forward"].items():
        per = f"{v['per_pair_ms']:>10.2f}" if "per_pair_ms" in v else ""
        rate = f"{v['gflops']:>9.1f}" if "gflops" in v else ""
        print(f"{k:<20}{v['median_ms']:>11.2f}{v['p10_ms']:>9.2f}{per}{rate}")
    if "train_step_fused" in r:
        t = r["train_step_fused"]
        print(
            f"train step (fused, SGD, batch {t['batch']}): median {t['median_ms']:.1f} ms, "
            f"p10 {t['p10_ms']:.1f} ms"
        )
    c = r["correlation_b1"]
    print(
        f"correlation {c['shape']}: fast {c['fast']['median_ms']:.2f} ms, reference loop "
        f"{c['reference_loop']['median_ms']:.2f} ms"
    )


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="vipose-bench-network", description=__doc__.split("\n")[0])
    add_json_option(ap)
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 5], help="forward batch sizes")
    ap.add_argument("--presets", nargs="+", default=["paper", "lite"], choices=sorted(_PRESETS))
    ap.add_argument("--reps", type=int, default=20, help="timed forward runs (default 20)")
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--train-batch", type=int, default=8)
    ap.add_argument("--train-reps", type=int, default=5, help="timed training steps; 0 = skip")
    ap.add_argument("--gemm-max", type=int, default=2048, metavar="N",
                    help="largest n of the n^3 matrix product timed for the roofline; the "
                         "size grows from 256 only while one product stays under 50 ms, so "
                         "an emulated bfloat16 stays quick (default 2048)")
    ap.add_argument("--predictor", action="store_true",
                    help="also time the tracker's traced forward: float32 / bfloat16 x "
                    "contiguous / channels-last weights, interleaved, with ratios")
    ap.add_argument("--runtimes", action="store_true",
                    help="also time the tracker's float32 forward under each installed "
                    "models.runtime (torch, onnxruntime), both heads, interleaved, with ratios")
    ap.add_argument("--profile", action="store_true",
                    help="also profile a fused batch-1 forward per preset, float32 and "
                    "bfloat16 (top ops by self time: what limits the next step)")
    ap.add_argument(
        "--device",
        choices=("auto", "cpu", "cuda"),
        default="auto",
        help="auto: CPU, and CUDA too when available",
    )
    args = ap.parse_args(argv)
    if args.threads < 1 or min(args.batch) < 1 or args.reps < 1 or args.gemm_max < 256:
        ap.error("--threads, --batch and --reps must be positive, --gemm-max at least 256")
    torch.set_num_threads(args.threads)
    devices = []
    if args.device in ("auto", "cpu"):
        devices.append(torch.device("cpu"))
    if args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            ap.error("--device cuda: no CUDA device")
        devices.append(torch.device("cuda"))
    env = {
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "python": sys.version.split()[0],
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "loadavg_before": round(os.getloadavg()[0], 2),
    }
    print(
        f"torch {env['torch']}, {env['threads']} threads, {env['cpu_count']} CPUs, "
        f"load {env['loadavg_before']}" + (f", CUDA {env['cuda']}" if env["cuda"] else "")
    )
    if env["loadavg_before"] > 0.5:
        print(
            "warning: the machine is busy (1-min load average "
            f"{env['loadavg_before']}); CPU times below may be inflated several-fold"
        )
    results = []
    env["gemm_gflops"] = {}
    for dev in devices:
        gemm = {str(dt).removeprefix("torch."): gemm_gflops(dev, dt, n_max=args.gemm_max)
                for dt in (torch.float32, torch.bfloat16)}
        env["gemm_gflops"][str(dev)] = {k: v["gflops"] for k, v in gemm.items()}
        env.setdefault("gemm_n", {})[str(dev)] = {k: v["n"] for k, v in gemm.items()}
        print(f"{dev}: matrix product {gemm['float32']['gflops']:.0f} GFLOP/s float32 "
              f"(n={gemm['float32']['n']}), {gemm['bfloat16']['gflops']:.0f} GFLOP/s bfloat16 "
              f"(n={gemm['bfloat16']['n']}), {env['threads']} threads, "
              f"CPU kernels {torch.backends.cpu.get_cpu_capability()}")
        for name in args.presets:
            r = bench_preset(
                name, dev, args.batch, args.reps, args.warmup, args.train_batch, args.train_reps
            )
            _print_result(r)
            if args.predictor:
                r["predictor"] = bench_predictor(name, dev, args.batch, args.reps, args.warmup)
                for bk, row in r["predictor"].items():
                    base = row["float32/contiguous"]
                    print(f"predictor {bk}: " + ", ".join(
                        f"{k} {v:.2f} ms ({v / base:.2f}x)" for k, v in row.items()))
            if args.runtimes and dev.type == "cpu":
                r["runtimes"] = bench_runtimes(name, args.batch, args.reps, args.warmup)
                for bk, row in r["runtimes"].items():
                    print(f"runtimes {bk}: " + ", ".join(
                        f"{k} {v:.2f} ms ({v / row[k.rsplit('/', 1)[0] + '/torch']:.2f}x)"
                        for k, v in row.items()))
            if args.profile:
                r["profile"] = {}
                for precision in ("float32", "bfloat16"):
                    rows = profile_forward(name, dev, precision, reps=max(3, args.reps // 2))
                    _print_profile(name, precision, rows)
                    r["profile"][precision] = rows
            results.append(r)
    env["loadavg_after"] = round(os.getloadavg()[0], 2)
    print(f"\nload average after: {env['loadavg_after']}")
    write_json({"env": env, "results": results}, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
