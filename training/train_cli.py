"""``vipose-train``: train a VIPose model (the paper's two stages) on CPU or CUDA.

Exit codes: 0 trained, 2 bad arguments or inputs, 1 failure, 130 interrupted
(the last checkpoint stays: run again with --resume).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from vipose.protocol.cli_args import add_json_option, write_json

log = logging.getLogger("vipose.train")

EXAMPLES = """\
examples:
  # the shipped lite weights (generic over the five built-in objects), CPU, ~1 h:
  vipose-train --out weights/lite.pt --preset lite --optimizer adam \\
      --synth-recordings 4 --stage1-minutes 40 --stage2-minutes 15
  # a generic model over 64 procedural objects, for objects it never saw:
  vipose-train --out generic.pt --objects procedural:0-63 --optimizer adam \\
      --synth-recordings 8 --data-dir data/train_procedural
  # one object, the paper's schedule (long on CPU), from your own recordings:
  vipose-train --out my_part.pt --objects ./my_part.ply --recordings rec1.mcap rec2.mcap
  # fine-tune the shipped model's visual head (what the service runs by default) on
  # one mesh for 20 minutes (no recordings: stage 1 on synthetic pairs only, the
  # perturbation mixture a tracker meets):
  vipose-train --out my_part.pt --init service/weights/lite.pt --objects ./my_part.ply \
      --stage2-epochs 0 --stage1-minutes 20 --optimizer adam --perturb tracking
  # a visibility head on top of trained weights (the rest of the network frozen):
  vipose-train --out lite_vis.pt --init service/weights/lite.pt --stage1-epochs 0 \
      --stage2-epochs 0 --visibility-minutes 10 --objects procedural:0-99 --occluder-prob 0.5
"""


_SCENE_OBJECTS = 5


class PairStream(IterableDataset):
    """Endless batches of training pairs, built inside the DataLoader worker (each
    worker owns its renderer: GL contexts do not cross processes)."""

    def __init__(self, objects: list[str], recordings: list[str], out_hw: tuple[int, int],
                 batch: int, synthetic_fraction: float, seed: int, imu_len: int,
                 sampler_options: dict | None = None,
                 recorded_options: dict | None = None) -> None:
        self.objects, self.recordings = objects, recordings
        self.out_hw, self.batch = out_hw, batch
        self.synthetic_fraction, self.seed, self.imu_len = synthetic_fraction, seed, imu_len
        self.sampler_options = dict(sampler_options or {})
        self.recorded_options = dict(recorded_options or {})

    def __iter__(self):
        wi = get_worker_info()
        seed = self.seed + 1000 * (wi.id if wi else 0)
        n_syn = int(round(self.batch * self.synthetic_fraction))
        n_rec = self.batch - n_syn
        syn = _pair_sampler(self.objects, self.out_hw, seed, **self.sampler_options) \
            if n_syn else None
        rec = _recorded_pairs(self.recordings, self.out_hw, self.imu_len, seed,
                              **self.recorded_options) if n_rec else None
        if rec is None and n_rec:
            raise RuntimeError("recorded pairs requested but no recordings given")
        while True:
            parts = []
            if syn is not None:
                parts.append(syn.sample_batch(n_syn))
            if rec is not None:
                parts.append(rec.sample_batch(n_rec))
            keys = ("img_t", "img_r", "label", "visible_fraction") + \
                (("imu",) if not n_syn else ())
            yield {k: np.concatenate([p[k] for p in parts]) for k in keys}


def _models(objects: list[str]):
    from vipose.datagen.models import named_model
    from vipose.objects.procedural import is_named_object
    from vipose.service.vision.meshes import load_mesh

    return [named_model(o) if is_named_object(o) else load_mesh(o) for o in objects]


def _pair_sampler(objects: list[str], out_hw: tuple[int, int], seed: int, **options):
    from vipose.training.pairs import PairSampler

    return PairSampler(_models(objects), out_hw=out_hw, seed=seed, **options)


def sampler_options(perturb: str, occluder_prob: float | None,
                    appearance_prob: float = 0.0) -> dict:
    """PairSampler keyword arguments of ``--perturb`` (``paper``: N(0, 10 deg^2) /
    N(0, (2 cm)^2) per axis; ``tracking``: :data:`~.pairs.TRACKING_PERTURB_MIX`),
    ``--occluder-prob`` (None: the sampler's default) and ``--appearance-prob``."""
    from vipose.training.pairs import TRACKING_PERTURB_MIX

    out: dict = {}
    if perturb == "tracking":
        out["perturb_mix"] = TRACKING_PERTURB_MIX
    elif perturb != "paper":
        raise ValueError(f"unknown perturbation {perturb!r}")
    if occluder_prob is not None:
        out["occluder_prob"] = float(occluder_prob)
    if not 0.0 <= appearance_prob <= 1.0:
        raise ValueError(f"--appearance-prob must be in [0, 1], got {appearance_prob:g}")
    if appearance_prob > 0:
        out["appearance_prob"] = float(appearance_prob)
    return out


def recorded_options(perturb: str, prior: bool, min_visible: float | None) -> dict:
    """RecordedPairs keyword arguments of ``--recorded-perturb`` (``default``: 2 deg /
    5 mm half the time; ``tracking``: :data:`~.recorded_pairs.TRACKING_RECORDED_MIX`
    on 80 % of pairs), ``--prior`` and ``--min-visible`` (None: the default)."""
    from vipose.training.recorded_pairs import TRACKING_RECORDED_MIX

    out: dict = {"prior": bool(prior)}
    if perturb == "tracking":
        out.update(perturb=0.8, perturb_mix=TRACKING_RECORDED_MIX)
    elif perturb != "default":
        raise ValueError(f"unknown recorded perturbation {perturb!r}")
    if min_visible is not None:
        out["min_visible"] = float(min_visible)
    return out


def load_rollouts(paths: list[str]) -> dict[str, np.ndarray]:
    """The estimates of ``vipose-eval --poses`` files, merged (later files win)."""
    out: dict[str, np.ndarray] = {}
    for p in paths:
        with np.load(p) as z:
            out.update({k: z[k] for k in z.files})
    return out


def _recorded_pairs(recordings: list[str], out_hw: tuple[int, int], imu_len: int, seed: int,
                    **options):
    if not recordings:
        return None
    from vipose.datagen.sequences import load_sequences
    from vipose.training.recorded_pairs import RecordedPairs

    return RecordedPairs(load_sequences(recordings), out_hw=out_hw, K=imu_len, seed=seed,
                         **options)


def _loader(stream: PairStream, workers: int) -> DataLoader:
    """``stream``'s batches rendered in ``workers`` spawned processes (0: in this one)."""
    return DataLoader(stream, batch_size=None, num_workers=workers,
                      multiprocessing_context="spawn" if workers else None,
                      prefetch_factor=4 if workers else None, persistent_workers=False)


def _validation(objects: list[str], recordings: list[str], out_hw, imu_len: int, seed: int,
                n: int, device: torch.device, rec_options: dict | None = None):
    """Fixed held-out pairs and two functions scoring a model on them: ``score(model,
    use_imu)`` (median pose errors) and ``score_visibility(model)`` (the visibility
    head against the pairs' true visible shares, :func:`.loop.visibility_metrics`)."""
    from vipose.service.vision.network import split_visibility
    from vipose.training.loop import batch_to_torch, visibility_metrics

    sets: dict[str, dict] = {"synthetic": _pair_sampler(objects, out_hw, seed).sample_batch(n)}
    rec = _recorded_pairs(recordings, out_hw, imu_len, seed, **(rec_options or {}))
    if rec is not None:
        sets["recorded"] = rec.sample_batch(n)

    def score_visibility(model) -> dict[str, float | None]:
        out = {}
        for name, b in sets.items():
            img_t, img_r, _, _ = batch_to_torch(b, device)
            with torch.no_grad():
                _, vis = split_visibility(model(img_t, img_r, None).cpu().numpy())
            if vis is not None:
                for k, v in visibility_metrics(vis, b["visible_fraction"]).items():
                    out[f"{name}_vis_{k}"] = v
        return out

    def score(model, use_imu: bool) -> dict[str, float]:
        out = {}
        for name, b in sets.items():
            img_t, img_r, imu, label = batch_to_torch(b, device)
            with torch.no_grad():
                pred = model(img_t, img_r, imu if (use_imu and imu is not None) else None)
            err = (pred[:, :6] - label).cpu().numpy()
            lab = label.cpu().numpy()
            for tag, e in (("", err), ("_identity", lab)):  # identity = predict no motion
                rot = np.median(np.linalg.norm(e[:, 3:], axis=1))
                trans = np.median(np.linalg.norm(e[:, :3], axis=1))
                out[f"{name}{tag}_rot_deg"] = float(np.degrees(rot))
                out[f"{name}{tag}_trans_cm"] = float(100 * trans)
        return out

    return score, score_visibility


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    p = argparse.ArgumentParser(
        prog="vipose-train",
        description="Train VIPose: stage 1 = visual branch + visual head on 7/8 synthetic "
        "pairs (rendered on the fly) and 1/8 recorded pairs; stage 2 = visual + inertial "
        "branches + a fresh fused head on recorded pairs with IMU. Paper hyper-parameters "
        "by default (SGD, batch 64, 30 + 20 epochs, cosine lr); checkpoints as it goes.",
        epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="final checkpoint path (.pt)")
    p.add_argument("--preset", choices=("lite", "paper"), default="lite")
    p.add_argument("--init", metavar="W.pt", default=None,
                   help="start from these weights (their network sizes and IMU normalisation; "
                   "--preset is then ignored): fine-tuning, e.g. of the generic model on one "
                   "mesh")
    p.add_argument("--perturb", choices=("paper", "tracking"), default="paper",
                   help="synthetic pairs' perturbation: paper = N(0, 10 deg^2) per Euler angle, "
                   "N(0, (2 cm)^2) per axis; tracking = a mixture of 0.2x (35 %%), 1x (45 %%) "
                   "and 2x (20 %%) those sigmas: the small offsets a tracker meets frame to "
                   "frame, and large ones to recover from")
    p.add_argument("--occluder-prob", type=float, default=None,
                   help="probability of an occluding shape in a synthetic pair (default 0.3)")
    p.add_argument("--appearance-prob", metavar="P", type=float, default=0.0,
                   help="share of synthetic pairs whose reference render shows the object in "
                   "another appearance than the image: a uniform random colour (what "
                   "--colour or a CAD mesh gives) or another object's procedural colours, "
                   "light intensity jittered; teaches shape over colour (default 0)")
    p.add_argument("--recorded-perturb", choices=("default", "tracking"), default="default",
                   help="recorded pairs' perturbation of the previous pose: default = 2 deg / "
                   "5 mm sigmas on half the pairs; tracking = 0.2x, 1x or 3x those on 80 %% "
                   "(the drift a tracker meets)")
    p.add_argument("--prior", action="store_true",
                   help="recorded pairs start at the gyro prior of the previous pose, as the "
                   "tracker does (tracking.gyro_prior): train the fused head for the residual")
    p.add_argument("--min-visible", type=float, default=None,
                   help="recorded pairs need the object this visible in the previous frame "
                   "(default 0.1; 0: every frame where any of it shows, slivers included)")
    p.add_argument("--rollouts", nargs="+", default=[], metavar="R.npz",
                   help="the tracker's own estimates on the --recordings (vipose-eval REC "
                   "--protocol tracking --poses R.npz): recorded pairs start from them "
                   "(DAgger-style), the drift the tracker meets rather than a drawn one")
    p.add_argument("--rollout-prob", type=float, default=0.5,
                   help="share of recorded pairs started from a rollout estimate, where one "
                   "is within 45 deg / 6 cm of the ground truth (default 0.5)")
    p.add_argument("--stage1-recorded-fraction", type=float, default=None,
                   help="share of each stage-1 batch from recorded pairs (default 1/8 with "
                   "recordings, the paper's; 0 without)")
    p.add_argument("--stage2-visual-weight", type=float, default=0.0,
                   help="stage 2 also trains the visual head on the same pairs with this "
                   "loss weight, so that the visual head (camera-only frames) is not eroded "
                   "(default 0: the paper)")
    p.add_argument("--objects", nargs="+", default=None, metavar="NAME_OR_MESH",
                   help="built-in names, procedural objects (procedural:<seed> or a range "
                   "procedural:<a>-<b>; plain:<seed> is that geometry without colour, as an "
                   "untextured CAD mesh; thin:<seed> a flat, elongated printed object) or "
                   "mesh files (default: the five built-ins = a model "
                   "generic over them); one object = a per-object model as the paper")
    p.add_argument("--recordings", nargs="*", default=[], help="vipose MCAP recordings")
    p.add_argument("--synth-recordings", type=int, default=0,
                   help="also synthesize N training recordings (seeds 1000+, never the test "
                   "seeds) into --data-dir")
    p.add_argument("--synth-seconds", type=float, default=20.0)
    p.add_argument("--data-dir", default="data/train", help="where synthesized recordings go")
    p.add_argument("--stage1-epochs", type=int, default=30)
    p.add_argument("--stage2-epochs", type=int, default=20)
    p.add_argument("--stage1-minutes", type=float, default=None, help="wall-clock cap, stage 1")
    p.add_argument("--stage2-minutes", type=float, default=None, help="wall-clock cap, stage 2")
    p.add_argument("--visibility-minutes", type=float, default=0.0, metavar="M",
                   help="after the stages (or alone, from --init), train a visibility head "
                        "for M wall-clock minutes on the frozen network: it predicts the "
                        "share of the object the camera crop shows, which the tracker "
                        "uses to gate the network's correction (tracking.visibility_gate_lo "
                        "/ _hi); 0 = none (default)")
    p.add_argument("--imu-pretrain-minutes", type=float, default=2.0,
                   help="RoNIN-like pre-training of the inertial branch (0 = off)")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--epoch-samples", type=int, default=8533)
    p.add_argument("--optimizer", choices=("sgd", "adam"), default="sgd")
    p.add_argument("--lr-scale", type=float, default=1.0,
                   help="multiply every learning rate of the paper's schedule")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="auto", help="auto, cpu or cuda")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: cores-1)")
    p.add_argument("--workers", type=int, default=1, help="pair-rendering worker processes")
    p.add_argument("--val-pairs", type=int, default=256)
    p.add_argument("--val-every", type=int, default=200, help="steps")
    p.add_argument("--resume", action="store_true", help="continue from the stage checkpoints")
    p.add_argument("--fp16", action="store_true", help="store the final weights in float16")
    add_json_option(p, "the final report")
    p.add_argument("--quiet", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``vipose-train``."""
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: "
                        "%(message)s")
    logging.getLogger("OpenGL").setLevel(logging.WARNING)
    try:
        return _train(args, argv)
    except KeyboardInterrupt:
        log.warning("interrupted: the stage checkpoints are kept; rerun with --resume")
        return 130


def _train(args: argparse.Namespace, argv: list[str]) -> int:
    from tqdm import tqdm

    from vipose.objects.builtin import BUILTIN_OBJECTS
    from vipose.objects.procedural import expand_object_names
    from vipose.service.vision import network as netm
    from vipose.training import loop as tr

    try:
        objects = expand_object_names(list(args.objects or BUILTIN_OBJECTS))
        _models(objects)
    except (KeyError, ValueError, OSError) as e:
        print(f"vipose-train: error: {e}", file=sys.stderr)
        return 2
    recordings = list(args.recordings)
    if args.synth_recordings:
        recordings += _synthesize_training_data(args, objects)
    missing = [r for r in recordings if not Path(r).is_file()]
    if missing:
        print(f"vipose-train: error: no such recording: {', '.join(missing)}", file=sys.stderr)
        return 2
    for name, x in (("--rollout-prob", args.rollout_prob),
                    ("--stage1-recorded-fraction", args.stage1_recorded_fraction)):
        if x is not None and not 0.0 <= x <= 1.0:
            print(f"vipose-train: error: {name} must be in [0, 1]", file=sys.stderr)
            return 2
    if args.rollouts and not recordings:
        print("vipose-train: error: --rollouts needs the --recordings they were made on",
              file=sys.stderr)
        return 2
    missing = [r for r in args.rollouts if not Path(r).is_file()]
    if missing:
        print(f"vipose-train: error: no such rollout file: {', '.join(missing)}", file=sys.stderr)
        return 2
    device = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available()
                          else ("cpu" if args.device == "auto" else args.device))
    threads = args.threads or max(1, (torch.get_num_threads() or 2) - args.workers)
    torch.set_num_threads(threads)
    torch.manual_seed(args.seed)  # weight init; data randomness comes from seeded Generators
    net_cfg = netm.lite_config() if args.preset == "lite" else netm.paper_config()
    init_model = None
    if args.init:
        try:
            init_model, init_meta = netm.load_checkpoint(args.init)
        except (netm.CheckpointError, OSError) as e:
            print(f"vipose-train: error: cannot load --init {args.init}: {e}", file=sys.stderr)
            return 2
        net_cfg = init_model.cfg
        log.info("starting from %s (stage %s)", args.init, init_meta.get("stage"))
    if recordings and init_model is None:
        # normalise the IMU input with the statistics of the recordings (per channel of
        # imu_window.CHANNELS, in the gravity-aligned frame)
        from vipose.datagen.sequences import load_sequences
        from vipose.service.vision.imu_window import gravity_aligned

        six = np.concatenate([gravity_aligned(s.imu_accel, s.imu_gyro, s.imu_orientation)
                              for s in load_sequences(recordings)])
        net_cfg = dataclasses.replace(
            net_cfg, imu_mean=tuple(float(x) for x in six.mean(0)),
            imu_std=tuple(float(max(x, 1e-3)) for x in six.std(0)))
        log.info("IMU normalisation from %d samples: mean %s, std %s", len(six),
                 np.round(net_cfg.imu_mean, 3).tolist(), np.round(net_cfg.imu_std, 3).tolist())
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    s1, s2 = tr.paper_stages((args.stage1_minutes, args.stage2_minutes))
    if not recordings:  # stage 1 without recorded pairs: synthetic pairs only
        s1 = dataclasses.replace(s1, synthetic_fraction=1.0)
    elif args.stage1_recorded_fraction is not None:
        s1 = dataclasses.replace(s1, synthetic_fraction=1.0 - args.stage1_recorded_fraction)
    try:
        pair_opts = sampler_options(args.perturb, args.occluder_prob, args.appearance_prob)
        rec_opts = recorded_options(args.recorded_perturb, args.prior, args.min_visible)
        if args.rollouts:
            rec_opts.update(rollouts=load_rollouts(args.rollouts), rollout_prob=args.rollout_prob)
    except (ValueError, OSError) as e:
        print(f"vipose-train: error: {e}", file=sys.stderr)
        return 2
    scale = args.lr_scale
    stages = []
    for s, ep in ((s1, args.stage1_epochs), (s2, args.stage2_epochs)):
        if ep <= 0:
            continue
        stages.append(dataclasses.replace(s, epochs=ep, lr=s.lr * scale, lr_end=s.lr_end * scale,
                                          head_lr=s.head_lr * scale,
                                          head_lr_end=s.head_lr_end * scale,
                                          visual_weight=(args.stage2_visual_weight
                                                         if s.name == "joint" else 0.0)))
    if any(s.name == "joint" for s in stages) and not recordings:
        print("vipose-train: error: stage 2 needs recordings with IMU (--recordings or "
              "--synth-recordings N), or pass --stage2-epochs 0", file=sys.stderr)
        return 2
    command = "vipose-train " + " ".join(shlex.quote(a) for a in argv)
    cfg = tr.TrainConfig(net=net_cfg.to_dict(), stages=tuple(stages), batch=args.batch,
                         epoch_samples=args.epoch_samples, optimizer=args.optimizer,
                         seed=args.seed, threads=threads, val_every=args.val_every,
                         objects=tuple(objects), recordings=tuple(recordings), command=command)
    # A generic model names what it was trained on as given (ranges unexpanded); a
    # per-object model carries its mesh's content hash, as the paper's models are.
    mesh_id = ("generic:" + ",".join(args.objects or BUILTIN_OBJECTS)) if len(objects) > 1 \
        else _models(objects)[0].content_hash
    meta: dict[str, Any] = {"object_mesh_hash": mesh_id, "objects": objects,
                            "training_command": command, "train_config": cfg.to_json()}
    report: dict[str, Any] = {"command": command, "device": str(device), "threads": threads,
                              "stages": {}}
    t_all = time.monotonic()
    model = None
    validate, validate_visibility = _validation(
        objects, recordings, (net_cfg.in_h, net_cfg.in_w), net_cfg.imu_len,
        args.seed + 424242, args.val_pairs, device, rec_opts)
    for i, stage in enumerate(stages):
        ck = out.with_suffix(f".stage{i + 1}.pt")
        state = None
        opt_state = None
        if args.resume and ck.exists():
            model, m, opt_state = tr.load_for_resume(ck)
            model.to(device)
            prog = m.get("stage_progress", {})
            if m.get("stage_done"):
                log.info("stage %s already done (%s), skipping", stage.name, ck)
                report["stages"][stage.name] = {"resumed": "done", **prog}
                continue
            state = tr.StageState(prog.get("samples", 0), prog.get("steps", 0),
                                  m.get("history", []))
            log.info("resuming stage %s from %d samples", stage.name, state.samples)
        if model is None:
            model = (init_model if init_model is not None else netm.VIPoseNet(net_cfg)).to(device)
            init_model = None
        if stage.name == "joint" and state is None and args.imu_pretrain_minutes > 0:
            from vipose.training.imu_pretrain import pretrain_inertial

            report["imu_pretrain"] = pretrain_inertial(model, args.imu_pretrain_minutes,
                                                       args.seed, device=device)
        stream = PairStream(objects, recordings, (net_cfg.in_h, net_cfg.in_w), args.batch,
                            stage.synthetic_fraction, args.seed + 17 * (i + 1), net_cfg.imu_len,
                            pair_opts, rec_opts)
        loader = _loader(stream, args.workers)
        total = stage.epochs * args.epoch_samples
        bar = tqdm(total=total, unit="pair", desc=f"stage {i + 1} ({stage.name})",
                   disable=args.quiet, file=sys.stderr, initial=state.samples if state else 0)

        def progress(done: int, tot: int, rec: dict, bar=bar) -> None:
            bar.update(done - bar.n)
            bar.set_postfix(loss=f"{rec['loss']:.3f}")

        use_imu = stage.name == "joint"
        t0 = time.monotonic()
        st = tr.run_stage(model, stage, cfg, iter(loader), device, ck, meta,
                          validate=lambda m, u=use_imu: validate(m, u), state=state,
                          optimizer_state=opt_state, progress=progress)
        bar.close()
        model.eval()
        final_val = validate(model, use_imu)
        report["stages"][stage.name] = {"samples": st.samples, "steps": st.steps,
                                        "minutes": round((time.monotonic() - t0) / 60, 2),
                                        "val": final_val}
        log.info("stage %s done: %d samples in %.1f min; %s", stage.name, st.samples,
                 (time.monotonic() - t0) / 60, json.dumps(final_val))
    if model is None and init_model is not None and args.visibility_minutes > 0:
        model = init_model.to(device)  # the visibility head alone, on the --init weights
    if model is None:
        print("vipose-train: error: no stage to run (give --stage1-epochs / --stage2-epochs, "
              "or --init with --visibility-minutes)", file=sys.stderr)
        return 2
    if args.visibility_minutes > 0:
        model = netm.add_visibility_head(model, args.seed).to(device)
        stream = PairStream(objects, recordings, (net_cfg.in_h, net_cfg.in_w), args.batch,
                            s1.synthetic_fraction, args.seed + 17 * 3, net_cfg.imu_len,
                            pair_opts, rec_opts)
        loader = _loader(stream, args.workers)
        bar = tqdm(total=None, unit="pair", desc="visibility head", disable=args.quiet,
                   file=sys.stderr)

        def vis_progress(done: int, rec: dict, bar=bar) -> None:
            bar.update(done - bar.n)
            bar.set_postfix(loss=f"{rec['loss']:.3f}")

        vrep = tr.train_visibility(model, iter(loader), device, args.visibility_minutes,
                                   lr=1e-3 * args.lr_scale, validate=validate_visibility,
                                   val_every=args.val_every, progress=vis_progress)
        bar.close()
        model.eval()
        vrep["val"] = validate_visibility(model)
        report["visibility"] = vrep
        log.info("visibility head: %d samples in %.1f min; %s", vrep["samples"],
                 vrep["minutes"], json.dumps(vrep["val"]))
    report["minutes"] = round((time.monotonic() - t_all) / 60, 2)
    meta["metrics"] = report
    meta["stage"] = "visibility" if args.visibility_minutes > 0 else stages[-1].name
    netm.save_checkpoint(out, model, meta, dtype=torch.float16 if args.fp16 else torch.float32)
    log.info("wrote %s (%.1f MB)", out, out.stat().st_size / 1e6)
    write_json(report, args.json)
    return 0


def scene_objects(objects: list[str], k: int, per_scene: int = _SCENE_OBJECTS) -> list[str]:
    """The objects of training recording k: all of them if they fit one scene (as the
    test scenes, at most ``per_scene``), else the next ``per_scene`` in turn, so that
    every object appears once the recordings have gone round."""
    if len(objects) <= per_scene:
        return list(objects)
    return [objects[(k * per_scene + j) % len(objects)] for j in range(per_scene)]


def _synthesize_training_data(args: argparse.Namespace, objects: list[str]) -> list[str]:
    """Training recordings with seeds 1000+ (test recordings use seeds below 1000)."""
    from vipose.datagen.synth import SynthConfig, synthesize

    d = Path(args.data_dir)
    d.mkdir(parents=True, exist_ok=True)
    paths = []
    combos = [("heavy", "aggressive"), ("medium", "calm"), ("heavy", "calm"),
              ("medium", "aggressive"), ("none", "calm"), ("none", "aggressive")]
    for k in range(args.synth_recordings):
        occ, mot = combos[k % len(combos)]
        seed = 1000 + args.seed * 100 + k
        scene = scene_objects(objects, k)
        p = d / f"train_{seed}_{occ}_{mot}.mcap"
        if not p.exists():
            log.info("synthesizing %s (%.0f s, %s)", p, args.synth_seconds, ", ".join(scene))
            synthesize(SynthConfig(objects=tuple(scene), seconds=args.synth_seconds, seed=seed,
                                   occlusion=occ, motion=mot), p)
        paths.append(str(p))
    return paths


if __name__ == "__main__":
    sys.exit(main())
