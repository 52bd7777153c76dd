"""The int8 graph of a checkpoint's visual head (``models.precision = "int8"``).

ONNX Runtime's static quantisation (QDQ): int8 weights per output channel and
uint8 activations whose ranges are calibrated on synthetic training pairs (the
tracking perturbation mix, half of them with an occluder), so that the graph
sees the inputs the tracker gives it. Only the convolutions are quantised by
default: they are most of the compute, and quantising the correlation's product
and the pose head too moved the outputs about four times as much
(docs/performance.md, "int8"). The graph is written beside the checkpoint
(``lite.pt`` -> ``lite.int8.onnx``) with the checkpoint file's sha256 in its
metadata, which the service checks before it runs it.

Examples::

    python -m vipose.training.quantize service/weights/lite.pt
    python -m vipose.training.quantize out/my.pt --pairs 512 --objects procedural:0-99 --json
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vipose.protocol.cli_args import JSON_STDOUT, add_json_option, write_json

__all__ = ["DEFAULT_CALIBRATION_OBJECTS", "calibration_pairs", "compare_outputs", "main",
           "quantize_visual_head"]

log = logging.getLogger(__name__)

#: Objects the calibration pairs show: training objects (never validation or test ones).
DEFAULT_CALIBRATION_OBJECTS = ("procedural:0-99",)
#: Operators quantised by default (see the module docstring).
DEFAULT_OPS = ("Conv",)


def calibration_pairs(objects: Sequence[str], n: int, seed: int, out_hw: tuple[int, int]
                      ) -> dict[str, np.ndarray]:
    """``n`` synthetic pairs of ``objects`` as the tracker's inputs: ``img_t`` and
    ``img_r`` (n, H, W, 3) uint8 and their ``label`` (n, 6)."""
    from vipose.objects.procedural import expand_object_names
    from vipose.training.pairs import TRACKING_PERTURB_MIX
    from vipose.training.train_cli import _pair_sampler

    with _pair_sampler(expand_object_names(list(objects)), out_hw, seed,
                       perturb_mix=TRACKING_PERTURB_MIX, occluder_prob=0.5) as sampler:
        return sampler.sample_batch(int(n))


def quantize_visual_head(checkpoint: str | Path, out: str | Path, pairs: dict[str, np.ndarray],
                         ops: Sequence[str] = DEFAULT_OPS) -> dict[str, Any]:
    """Write the int8 graph of ``checkpoint``'s visual head to ``out``, calibrated on
    ``pairs`` (:func:`calibration_pairs`); returns what was done (JSON-able)."""
    import onnx
    from onnxruntime import __version__ as ort_version
    from onnxruntime.quantization import (
        CalibrationDataReader,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    from vipose.service.vision.network import fold_batchnorm, load_checkpoint
    from vipose.service.vision.runtime import INT8_WEIGHTS_KEY, export_onnx, file_sha256

    model, _ = load_checkpoint(checkpoint)
    graph = export_onnx(fold_batchnorm(model), with_imu=False)
    n = len(pairs["img_t"])

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.i = 0

        def get_next(self) -> dict[str, np.ndarray] | None:
            if self.i >= n:
                return None
            j = slice(self.i, self.i + 8)
            self.i += 8
            return {"img_t": pairs["img_t"][j], "img_r": pairs["img_r"][j]}

    with tempfile.TemporaryDirectory(prefix="vipose-quantize-") as tmp:
        f32, pre, q = (Path(tmp) / name for name in ("f32.onnx", "pre.onnx", "int8.onnx"))
        f32.write_bytes(graph)
        quant_pre_process(str(f32), str(pre))
        quantize_static(str(pre), str(q), Reader(), quant_format=QuantFormat.QDQ,
                        per_channel=True, activation_type=QuantType.QUInt8,
                        weight_type=QuantType.QInt8, op_types_to_quantize=list(ops))
        qmodel = onnx.load(str(q))
    info = {"checkpoint": str(checkpoint), "weights_sha256": file_sha256(checkpoint),
            "ops": list(ops), "calibration_pairs": n, "onnxruntime": ort_version}
    for key, value in ((INT8_WEIGHTS_KEY, info["weights_sha256"]),
                       ("vipose.int8", json.dumps({k: info[k] for k in
                                                   ("ops", "calibration_pairs", "onnxruntime")}))):
        prop = qmodel.metadata_props.add()
        prop.key, prop.value = key, value
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_out = out.with_name(out.name + ".tmp")
    onnx.save(qmodel, str(tmp_out))
    tmp_out.replace(out)
    info["out"] = str(out)
    info["bytes"] = out.stat().st_size
    return info


def compare_outputs(checkpoint: str | Path, graph: bytes, pairs: dict[str, np.ndarray]
                    ) -> dict[str, float]:
    """How far the int8 graph's outputs are from the float32 forward's on ``pairs``:
    median and largest translation (m) and rotation (rad) differences."""
    from vipose.service.vision.network import load_checkpoint
    from vipose.service.vision.refiner import NetworkPredictor

    model, _ = load_checkpoint(checkpoint)
    f32 = NetworkPredictor(model, use_imu=False, runtime="onnxruntime")
    i8 = NetworkPredictor(model, use_imu=False, precision="int8", int8_graph=graph)

    def run(predict: NetworkPredictor) -> np.ndarray:  # in batches of 8, as calibrated
        return np.concatenate([predict(pairs["img_t"][i:i + 8], pairs["img_r"][i:i + 8], None)
                               for i in range(0, len(pairs["img_t"]), 8)])

    a, b = run(f32), run(i8)
    dt = np.linalg.norm(a[:, :3] - b[:, :3], axis=1)
    dw = np.linalg.norm(a[:, 3:] - b[:, 3:], axis=1)
    return {"pairs": len(a), "median_dt_m": float(np.median(dt)), "max_dt_m": float(dt.max()),
            "median_dw_rad": float(np.median(dw)), "max_dw_rad": float(dw.max()),
            "runs_int8": i8.precision == "int8"}


def build_parser() -> argparse.ArgumentParser:
    """The command line (see the module docstring)."""
    p = argparse.ArgumentParser(
        prog="python -m vipose.training.quantize",
        description="Make the int8 graph of a checkpoint's visual head for "
                    "models.precision = \"int8\": ONNX Runtime static quantisation calibrated "
                    "on synthetic training pairs, written beside the checkpoint "
                    "(<stem>.int8.onnx) and tied to its bytes. Exit codes: 0 written, "
                    "1 quantisation failed, 2 bad arguments or checkpoint.",
        epilog="examples:\n  python -m vipose.training.quantize service/weights/lite.pt\n"
               "  python -m vipose.training.quantize out/my.pt --pairs 512 --json",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", help="a vipose-train checkpoint (.pt)")
    p.add_argument("--out", default=None,
                   help="where to write it (default: beside the checkpoint, <stem>.int8.onnx, "
                        "where the service looks)")
    p.add_argument("--pairs", type=int, default=256,
                   help="calibration pairs (default 256)")
    p.add_argument("--check-pairs", type=int, default=64,
                   help="pairs of another seed on which the int8 outputs are compared with "
                        "float32's (default 64; 0: no comparison)")
    p.add_argument("--objects", nargs="+", default=list(DEFAULT_CALIBRATION_OBJECTS),
                   help="objects of the calibration pairs: training objects, never "
                        "validation or test ones (default procedural:0-99)")
    p.add_argument("--ops", nargs="+", default=list(DEFAULT_OPS),
                   help="ONNX operators to quantise (default Conv)")
    p.add_argument("--seed", type=int, default=11, help="seed of the calibration pairs")
    add_json_option(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command; returns the exit code."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    ckpt = Path(args.checkpoint)
    if not ckpt.is_file():
        print(f"quantize: error: checkpoint {ckpt} not found", file=sys.stderr)
        return 2
    if args.pairs < 8 or args.check_pairs < 0:
        print("quantize: error: --pairs must be >= 8 and --check-pairs >= 0", file=sys.stderr)
        return 2
    from vipose.service.vision.network import CheckpointError, load_checkpoint
    from vipose.service.vision.renderer import rasterize_inline
    from vipose.service.vision.runtime import int8_graph_path, read_int8_graph

    try:
        model, _ = load_checkpoint(ckpt)
    except (CheckpointError, OSError) as e:
        print(f"quantize: error: cannot load {ckpt}: {e}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else int8_graph_path(ckpt)
    hw = (model.cfg.in_h, model.cfg.in_w)
    rasterize_inline()
    t0 = time.perf_counter()
    try:
        log.info("rendering %d calibration pairs of %s", args.pairs, " ".join(args.objects))
        pairs = calibration_pairs(args.objects, args.pairs, args.seed, hw)
        info = quantize_visual_head(ckpt, out, pairs, args.ops)
        if args.check_pairs:
            check = calibration_pairs(args.objects, args.check_pairs, args.seed + 1, hw)
            graph = read_int8_graph(ckpt) if out == int8_graph_path(ckpt) else out.read_bytes()
            info["check"] = compare_outputs(ckpt, graph, check)
    except Exception as e:
        print(f"quantize: error: {e}", file=sys.stderr)
        return 1
    info["seconds"] = round(time.perf_counter() - t0, 1)
    write_json(info, args.json)
    if args.json != JSON_STDOUT:
        check = info.get("check")
        extra = "" if not check else (
            f"; int8 - float32 on {check['pairs']} other pairs: median "
            f"{check['median_dt_m'] * 1e3:.2f} mm / {np.degrees(check['median_dw_rad']):.2f} deg, "
            f"largest {check['max_dt_m'] * 1e3:.1f} mm / {np.degrees(check['max_dw_rad']):.1f} deg")
        print(f"wrote {out} ({info['bytes'] / 1e6:.1f} MB, {' '.join(args.ops)} in int8, "
              f"{info['calibration_pairs']} calibration pairs, {info['seconds']} s){extra}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
