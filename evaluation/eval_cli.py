"""``vipose-eval``: the paper's Table I for recordings, VIPose against baselines,
under the tracking protocol (never reset: the headline) and the paper's (reset
from ground truth on loss).

Offline (no Zenoh), on the service's tracking code path (:mod:`vipose.service.vision.tracker`).
Exit codes: 0 done, 2 bad arguments or unreadable inputs, 1 failure.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

from vipose.protocol.cli_args import add_json_option, write_json
from vipose.service.vision.imu_propagation import (
    DEFAULT_PRIOR_ROTATION_GAIN,
    DEFAULT_PRIOR_TRANSLATION_GAIN,
    DEFAULT_PRIOR_VELOCITY,
    DEFAULT_VISIBILITY_GATE,
)
from vipose.service.vision.precision import PRECISIONS
from vipose.service.vision.runtime import DEFAULT_RUNTIME, RUNTIMES, Int8GraphError, read_int8_graph
from vipose.service.vision.tracker import DEFAULT_LOSS_MIN_FRAMES, TrackerConfig
from vipose.service.vision.translation_filter import DEFAULT_FILTER, TranslationFilter

log = logging.getLogger("vipose.eval")

DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "service" / "weights" / "lite.pt"

#: The filter's default noise in the units of --translation-filter.
_FILTER_NOISE = (TranslationFilter().accel_sigma, TranslationFilter().lateral_sigma * 1e3,
                 TranslationFilter().depth_sigma * 1e3)

#: The methods run when ``--methods`` is not given (every one is in --help).
DEFAULT_METHODS = ("vipose", "visual", "prior", "imu", "constant")

EXAMPLES = """\
examples:
  vipose-eval test.mcap                               # shipped lite weights, both protocols
  vipose-eval a.mcap b.mcap --model my.pt --json out/eval.json --plots out/
  vipose-eval a.mcap --methods constant imu          # baselines only (no network)
  vipose-eval a.mcap --protocol tracking --methods fused fused+prior visual+prior visual prior
                                                      # the gyro-prior ablation, no resets
"""


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    from vipose.evaluation.evaluate import METHODS, PROTOCOLS

    p = argparse.ArgumentParser(
        prog="vipose-eval",
        description="Track every object of each recording from its ground-truth first pose "
        "and report ADD / ADD-S AUC (0-100, YCB-Video style), losses and speed for VIPose "
        "and, on the same frames, the baselines, under two protocols: tracking (never reset, "
        "what a user without ground truth gets) and paper (re-initialised from ground truth "
        "by the paper's loss criterion, re-inits counted). Methods: vipose (the service's "
        "default: the visual head from the gyro prior; without the prior on recordings "
        "without IMU), "
        "fused (the paper's VIPose, no prior), fused+prior, visual+prior, visual (no IMU), "
        "prior (gyro prior alone), imu (rotation about the camera), constant.",
        epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("recordings", nargs="+", help="vipose MCAP recordings with ground truth")
    p.add_argument("--model", default=str(DEFAULT_MODEL),
                   help="checkpoint (default: the shipped lite weights)")
    p.add_argument("--visual-model", default=None,
                   help="checkpoint whose visual head the visual methods (visual, visual+prior, "
                   "and vipose where it is the visual head) run, e.g. another run's stage-1 model "
                   "(default: --model's visual head, as the service)")
    p.add_argument("--methods", nargs="+", choices=list(METHODS), default=list(DEFAULT_METHODS),
                   help=f"default: {' '.join(DEFAULT_METHODS)}")
    p.add_argument("--protocol", choices=[*PROTOCOLS, "both"], default="both",
                   help="tracking (no resets), paper (ground-truth resets) or both (default)")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--precision", choices=PRECISIONS, default="float32",
                   help="network precision, as the service's models.precision (default "
                   "float32, the service's default); auto = bfloat16 where native (AMX); "
                   "int8 = the visual head's int8 graph beside the checkpoint "
                   "(python -m vipose.training.quantize makes it)")
    p.add_argument("--runtime", choices=RUNTIMES, default=DEFAULT_RUNTIME,
                   help=f"inference runtime, as the service's models.runtime (default "
                   f"{DEFAULT_RUNTIME}, the service's default)")
    p.add_argument("--full-decode", action="store_true",
                   help="decode every JPEG frame at full size (default: at 1/2 or 1/4 where "
                   "every crop allows, as the service's tracking.reduced_decode does)")
    p.add_argument("--iterations", type=int, default=1, metavar="N",
                   help="network passes per frame, as the service's tracking.iterations: 2+ "
                   "renders again at the estimate and corrects it with the visual head "
                   "(default 1)")
    p.add_argument("--recover-s", type=float, default=1.0, metavar="S",
                   help="seconds a lost object is still tracked and may come back, as the "
                   "service's tracking.recover_s (tracking protocol; default 1.0)")
    p.add_argument("--prior-gain", type=float, nargs=2,
                   default=(DEFAULT_PRIOR_ROTATION_GAIN, DEFAULT_PRIOR_TRANSLATION_GAIN),
                   metavar=("ROT", "TRANS"),
                   help="fractions of the network's rotation and translation residual applied "
                   "from the gyro prior, as the service's tracking.prior_rotation_gain / "
                   "prior_translation_gain (default: the service's, "
                   f"{DEFAULT_PRIOR_ROTATION_GAIN:g} {DEFAULT_PRIOR_TRANSLATION_GAIN:g})")
    p.add_argument("--prior-max-step", type=float, nargs=2, default=None,
                   metavar=("DEG", "MM"),
                   help="largest residual rotation (degrees) and translation (mm) per camera "
                   "period applied from the gyro prior, as the service's "
                   "tracking.prior_max_step (default: no limit)")
    p.add_argument("--prior-velocity", type=float, default=DEFAULT_PRIOR_VELOCITY, metavar="F",
                   help="fraction of the object's smoothed camera-frame velocity added to the "
                   "gyro prior's position, as the service's tracking.prior_velocity "
                   f"(default: the service's, {DEFAULT_PRIOR_VELOCITY:g}; 0 = off)")
    p.add_argument("--visibility-gate", type=float, nargs=2, default=DEFAULT_VISIBILITY_GATE,
                   metavar=("LO", "HI"),
                   help="with a model that has a visibility head: from the gyro prior, no "
                   "residual where it sees under LO of the object, all of it from HI up, "
                   "ramped between, as the service's tracking.visibility_gate_lo / _hi "
                   f"(default: the service's, {DEFAULT_VISIBILITY_GATE[0]:g} "
                   f"{DEFAULT_VISIBILITY_GATE[1]:g}; 0 0 = off; weights without the head "
                   "are never gated)")
    p.add_argument("--translation-filter", type=float, nargs=3, default=None,
                   metavar=("ACCEL", "LATERAL_MM", "DEPTH_MM"),
                   help="the inertial position filter (accelerometer-driven Kalman filter, "
                   "replacing --prior-velocity), as the service's tracking.translation_filter: "
                   "white acceleration the model misses (m/s^2/sqrt(Hz)) and one visual "
                   "estimate's lateral and depth error (mm); default: "
                   + ("on, " + " ".join(f"{v:g}" for v in _FILTER_NOISE) if DEFAULT_FILTER
                      else "off"))
    p.add_argument("--no-translation-filter", action="store_true",
                   help="the constant-velocity prior (--prior-velocity) instead of the filter")
    p.add_argument("--filter-gate", type=float, default=TranslationFilter().gate, metavar="NIS",
                   help="normalised innovation (3 dof) above which the filter down-weights "
                   f"a visual estimate (default {TranslationFilter().gate:g}; inf = never)")
    p.add_argument("--filter-visibility", type=float, nargs=2,
                   default=TranslationFilter().visibility_ramp, metavar=("LO", "HI"),
                   help="with a visibility head: weigh each visual estimate in the filter "
                   "by 0 under LO visible, 1 from HI up (default "
                   f"{' '.join(f'{v:g}' for v in TranslationFilter().visibility_ramp)}; "
                   "0 0: off)")
    p.add_argument("--filter-in-view-tau", type=float, default=TranslationFilter().in_view_tau_s,
                   metavar="S",
                   help="time constant (s) of the decay of the object's camera-frame velocity "
                   f"toward keeping it in view (default {TranslationFilter().in_view_tau_s:g}; "
                   "inf: none)")
    p.add_argument("--filter-output", choices=("filtered", "visual"), default="filtered",
                   help="report the filter's position (default) or the visual estimate's, "
                   "the filter then only predicting the next prior")
    p.add_argument("--loss-min-frames", type=int, default=DEFAULT_LOSS_MIN_FRAMES, metavar="N",
                   help="frames the loss criterion's window must hold before it may declare "
                   "a loss, as the service's tracking.loss_min_frames (default: the service's, "
                   f"{DEFAULT_LOSS_MIN_FRAMES}; 1 = the paper)")
    p.add_argument("--max-frames", type=int, default=None, help="only the first N frames")
    add_json_option(p, "every figure")
    p.add_argument("--plots", metavar="DIR", help="write accuracy curves + a contact sheet")
    p.add_argument("--poses", metavar="OUT.npz",
                   help="write the first method's estimates under the first protocol: one "
                   "(frames, 4, 4) array per recording/object, NaN where not scored; "
                   "vipose-train --rollouts trains from them (the tracker's own drift)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``vipose-eval``."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.iterations < 1 or args.recover_s < 0:
        parser.error("--iterations must be at least 1 and --recover-s not negative")
    if not all(0.0 < g <= 1.0 for g in args.prior_gain):
        parser.error("--prior-gain values must be in (0, 1]")
    if not 1 <= args.loss_min_frames <= TrackerConfig().loss_window:
        parser.error(f"--loss-min-frames must be in 1..{TrackerConfig().loss_window} (the loss "
                     "window)")
    if not 0.0 <= args.prior_velocity <= 1.0:
        parser.error("--prior-velocity must be in [0, 1]")
    if not 0.0 <= args.visibility_gate[0] <= args.visibility_gate[1] <= 1.0:
        parser.error("--visibility-gate needs 0 <= LO <= HI <= 1")
    if args.prior_max_step is not None and not all(x > 0 for x in args.prior_max_step):
        parser.error("--prior-max-step values must be positive")
    translation_filter = None
    if args.translation_filter is not None and args.no_translation_filter:
        parser.error("--translation-filter and --no-translation-filter contradict each other")
    if args.translation_filter is not None or (DEFAULT_FILTER and not args.no_translation_filter):
        acc, lat, dep = args.translation_filter or _FILTER_NOISE
        try:
            translation_filter = TranslationFilter(acc, lat * 1e-3, dep * 1e-3,
                                                   gate=args.filter_gate,
                                                   visibility_ramp=tuple(
                                                       args.filter_visibility),
                                                   in_view_tau_s=args.filter_in_view_tau,
                                                   filtered=args.filter_output == "filtered")
        except ValueError as e:
            parser.error(f"--translation-filter / --filter-gate: {e}")
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("OpenGL").setLevel(logging.WARNING)
    import torch
    from tqdm import tqdm

    from vipose.datagen.sequences import load_sequences
    from vipose.evaluation.evaluate import PROTOCOLS, evaluate, method_spec, summarize
    from vipose.replay.recording import RecordingError
    from vipose.service.vision.network import CheckpointError, load_checkpoint
    from vipose.service.vision.refiner import NetworkPredictor
    from vipose.service.vision.renderer import Renderer, rasterize_inline
    from vipose.service.vision.tracker import prior_settings

    rasterize_inline()  # the tracker's crop renders, as in the service

    torch.set_num_threads(args.threads)
    try:
        seqs = load_sequences(args.recordings)
    except (RecordingError, OSError, ValueError) as e:
        print(f"vipose-eval: error: {e}", file=sys.stderr)
        return 2
    if args.max_frames:
        for s in seqs:
            _truncate(s, args.max_frames)
    predictors = {}
    net_hw = (120, 160)
    model_meta: dict = {}
    heads = {h for m in args.methods for h in (method_spec(m).head,
                                                method_spec(m, has_imu=False).head)} - {None}
    vpath = None
    if heads:
        try:
            model, model_meta = load_checkpoint(args.model)
        except (CheckpointError, OSError) as e:
            print(f"vipose-eval: error: cannot load model {args.model}: {e}", file=sys.stderr)
            return 2
        net_hw = (model.cfg.in_h, model.cfg.in_w)
        visual = model
        vpath = args.visual_model
        if vpath:
            try:
                visual, _ = load_checkpoint(vpath)
            except (CheckpointError, OSError) as e:
                print(f"vipose-eval: error: cannot load model {vpath}: {e}", file=sys.stderr)
                return 2
            if (visual.cfg.in_h, visual.cfg.in_w) != net_hw:
                print("vipose-eval: error: --visual-model has another input size",
                      file=sys.stderr)
                return 2
        int8 = {}
        if args.precision == "int8":  # the int8 graphs of the checkpoints' visual heads
            try:
                int8 = {p: read_int8_graph(p) for p in {args.model, vpath or args.model}}
            except Int8GraphError as e:
                print(f"vipose-eval: error: --precision int8: {e}", file=sys.stderr)
                return 2
        predictors = {"fused": NetworkPredictor(model, use_imu=True, precision=args.precision,
                                                runtime=args.runtime,
                                                int8_graph=int8.get(args.model)),
                      "visual": NetworkPredictor(visual, use_imu=False,
                                                 precision=args.precision, runtime=args.runtime,
                                                 int8_graph=int8.get(vpath or args.model))}
    protocols = list(PROTOCOLS) if args.protocol == "both" else [args.protocol]
    for s in seqs:
        if len(s.imu_stamps) == 0:
            log.info("%s has no IMU: vipose runs the camera-only method (visual head, no "
                     "prior) there; methods that need the IMU are skipped", s.name)
    total = sum(s.n_frames for s in seqs) * len(args.methods) * len(protocols)
    bar = tqdm(total=total, unit="frame", desc="evaluating", disable=args.quiet,
               file=sys.stderr)
    t0 = time.perf_counter()
    results, summaries = {}, {}
    with Renderer() as renderer:
        config = TrackerConfig(net_hw=net_hw, reduced_decode=not args.full_decode,
                               iterations=args.iterations, recover_s=args.recover_s,
                               loss_min_frames=args.loss_min_frames,
                               **{**prior_settings(*args.prior_gain,
                                                   *(args.prior_max_step or (0.0, 0.0)),
                                                   velocity=args.prior_velocity,
                                                   visibility_gate=tuple(args.visibility_gate)),
                                  "translation_filter": translation_filter})
        for protocol in protocols:
            results[protocol] = evaluate(seqs, args.methods, predictors, renderer, config,
                                         progress=bar.update,
                                         keep_poses=bool(args.plots or args.poses),
                                         protocol=protocol)
            summaries[protocol] = summarize(results[protocol])
    bar.close()
    out = {"recordings": args.recordings, "model": args.model if predictors else None,
           "visual_model": (vpath or args.model) if predictors else None,
           "model_meta": {k: model_meta.get(k) for k in ("preset", "object_mesh_hash",
                                                         "training_command", "stage")},
           "precision": predictors["visual"].precision if predictors else None,
           "runtime": predictors["fused"].runtime if predictors else None,
           "reduced_decode": config.reduced_decode,
           "tracker": {"iterations": config.iterations, "recover_s": config.recover_s,
                       "prior_gain": list(args.prior_gain),
                       "prior_max_step": args.prior_max_step,
                       "prior_velocity": args.prior_velocity,
                       "visibility_gate": list(args.visibility_gate),
                       "loss_min_frames": args.loss_min_frames,
                       "translation_filter": None if translation_filter is None else {
                           "accel_sigma": translation_filter.accel_sigma,
                           "lateral_mm": translation_filter.lateral_sigma * 1e3,
                           "depth_mm": translation_filter.depth_sigma * 1e3,
                           "gate": translation_filter.gate,
                           "filtered": translation_filter.filtered,
                           "visibility_ramp": list(translation_filter.visibility_ramp),
                           "in_view_tau_s": translation_filter.in_view_tau_s}},
           "wall_s": round(time.perf_counter() - t0, 2), "protocols": summaries}
    for protocol in protocols:
        print(format_table(summaries[protocol], protocol))
        print()
    # numpy scalars -> plain JSON numbers
    write_json(json.loads(json.dumps(out, default=float)), args.json)
    if args.plots:
        write_plots(Path(args.plots), results[protocols[0]], seqs)
    if args.poses:
        first = results[protocols[0]][args.methods[0]]
        np.savez_compressed(args.poses, **estimate_arrays(first, seqs))
        log.info("wrote %s (%s, %s protocol)", args.poses, args.methods[0], protocols[0])
    return 0


def estimate_arrays(result, seqs) -> dict[str, np.ndarray]:
    """``{"<recording>/<object>": (frames, 4, 4)}`` of a method's kept estimates
    (camera-from-object, m), NaN on frames it did not score."""
    n_frames = {s.name: s.n_frames for s in seqs}
    out = {}
    for key, sc in result.objects.items():
        arr = np.full((n_frames[key.rsplit("/", 1)[0]], 4, 4), np.nan)
        for f, T in sc.poses.items():
            arr[f] = T
        out[key] = arr
    return out


def _truncate(seq, n: int) -> None:
    seq.frame_stamps = seq.frame_stamps[:n]
    seq.frames = seq.frames[:n]
    seq.gt = {k: v[:n] for k, v in seq.gt.items()}
    seq.visible = {k: v[:n] for k, v in seq.visible.items()}


def format_table(summary: dict, protocol: str = "paper") -> str:
    """Table I for one protocol: one row per method, pooled AUCs, by-visibility
    ADD-S, losses (false ones among them), re-inits (per 1,000 object-frames), fps."""
    title = {"tracking": "tracking protocol (started once from ground truth, never reset)",
             "paper": "paper protocol (re-initialised from ground truth on loss)"}[protocol]
    lines = [f"== {title}",
             f"{'method':<13}{'ADD AUC':>9}{'ADD-S AUC':>11}{'ADD-S >75%':>12}"
             f"{'25-75%':>9}{'<25%':>8}{'losses':>8}{'false':>7}{'re-inits':>10}"
             f"{'/1000':>7}{'fps':>8}"]

    def f(x):
        return "   -" if x is None else f"{x:.2f}"

    for m, s in summary.items():
        bv, po, lo = s["by_visibility"], s["pooled"], s["losses"]
        fps = "-" if s["fps"] is None else f"{s['fps']:.1f}"
        rate = "-" if po["reinits_per_1000"] is None else f"{po['reinits_per_1000']:.1f}"
        lines.append(f"{m:<13}{f(po['add_auc']):>9}{f(po['adds_auc']):>11}"
                     f"{f(bv['>75%']['adds_auc']):>12}{f(bv['25-75%']['adds_auc']):>9}"
                     f"{f(bv['<25%']['adds_auc']):>8}{lo['declared']:>8}{lo['false']:>7}"
                     f"{po['reinits']:>10}{rate:>7}{fps:>8}"
                     + (f"  (skipped, no IMU: {', '.join(s['skipped'])})" if s["skipped"] else "")
                     + (f"  (camera-only: {', '.join(s['camera_only'])})"
                        if s["camera_only"] else ""))
    objs = sorted({o for s in summary.values() for o in s["objects"]})
    lines.append("")
    lines.append("per object ADD / ADD-S AUC, losses / re-inits:")
    for o in objs:
        cells = []
        for m, s in summary.items():
            r = s["objects"].get(o)
            if r:
                cells.append(f"{m} {r['add_auc']:.1f}/{r['adds_auc']:.1f}/"
                             f"{r['losses']}/{r['reinits']}")
        lines.append(f"  {o:<32} " + "  ".join(cells))
    return "\n".join(lines)


def write_plots(out_dir: Path, results: dict, seqs: list) -> None:
    """accuracy_add.png, accuracy_adds.png and contact_sheet.png under ``out_dir``."""
    import cv2

    from vipose.evaluation.drawing import PALETTE, contact_sheet, draw_model, plot_curves
    from vipose.evaluation.metrics import accuracy_curve

    out_dir.mkdir(parents=True, exist_ok=True)
    for kind in ("add", "adds"):
        curves = {}
        for m, r in results.items():
            errs = [e for sc in r.objects.values() for e in getattr(sc, kind)]
            curves[m] = accuracy_curve(np.array(errs))
        img = plot_curves(curves, f"{kind.upper().replace('ADDS', 'ADD-S')} accuracy vs threshold")
        cv2.imwrite(str(out_dir / f"accuracy_{kind}.png"), img)
    # contact sheet: 9 frames of the first sequence, VIPose (or the first method) drawn
    method = "vipose" if "vipose" in results else next(iter(results))
    seq = seqs[0]
    r = results[method]
    tiles = []
    n = seq.n_frames
    for f in np.linspace(1, n - 1, 9).astype(int):
        img = cv2.cvtColor(seq.image(int(f)), cv2.COLOR_RGB2BGR)
        for i, (oid, model) in enumerate(seq.models.items()):
            sc = r.objects.get(f"{seq.name}/{oid}")
            if sc is None or int(f) not in sc.poses:
                continue
            draw_model(img, seq.intr.K, sc.poses[int(f)], model, PALETTE[i % len(PALETTE)], oid)
        cv2.putText(img, f"{method} frame {f}", (10, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.7,
                    (255, 255, 255), 2, cv2.LINE_AA)
        tiles.append(img)
    cv2.imwrite(str(out_dir / "contact_sheet.png"), contact_sheet(tiles))


if __name__ == "__main__":
    sys.exit(main())
