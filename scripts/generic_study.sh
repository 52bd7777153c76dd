#!/usr/bin/env bash
# Generic vs per-object models (issue 4, "beyond the paper"): trains, if missing,
#   - a per-object model of cracker_box (the paper's way),
#   - a generic model over 64 procedural objects (procedural:0-63, no built-in), and
#   - a generic model over those and four built-ins (sugar_box held out, unseen),
# all with the same budget (80k stage-1 pairs, 35k stage-2 pairs, lite preset, CPU),
# then evaluates them and the shipped lite weights (generic over the five built-ins)
# with vipose-eval on three fixed test sets that no training run saw (seeds < 1000):
#   builtin        the five built-ins        data/test/test_heavy_{calm,aggressive}.mcap
#   proc_seen      procedural:0-4 (in the generic model's training set)
#   proc_unseen    procedural:900-904 (in no training set)
# Output: a table on stdout and out/study/study.json. Training takes 25-55 min per
# model on 2 cores (synthesis of the training recordings included); the
# evaluations ~3 min on an idle machine.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
OUT=out/study
mkdir -p "$OUT" data/test
train() {  # name data-dir synth-recordings objects...
  local name=$1 dir=$2 n=$3; shift 3
  [ -f "$OUT/$name.pt" ] || .venv/bin/vipose-train --out "$OUT/$name.pt" --preset lite \
    --optimizer adam --objects "$@" --synth-recordings "$n" --synth-seconds 20 \
    --data-dir "$dir" --batch 32 --epoch-samples 5000 --stage1-epochs 16 --stage2-epochs 7 \
    --stage1-minutes 50 --stage2-minutes 20 --imu-pretrain-minutes 3 --val-pairs 256 \
    --val-every 300 --fp16 --json "$OUT/$name.train.json" --quiet
}
train per_object_cracker_box data/train_cracker_box 4 cracker_box
train generic_procedural data/train_procedural 8 procedural:0-63
train generic_holdout_sugar_box data/train_holdout 8 cracker_box tomato_soup_can \
  mustard_bottle large_clamp procedural:0-63
synth() {  # out seed motion objects...
  local out=$1 seed=$2 motion=$3; shift 3
  [ -f "$out" ] || .venv/bin/vipose-synth --out "$out" --seed "$seed" --occlusion heavy \
    --motion "$motion" --seconds 20 --objects "$@" --quiet
}
synth data/test/test_heavy_calm.mcap 1 calm cracker_box sugar_box tomato_soup_can \
  mustard_bottle large_clamp
synth data/test/test_heavy_aggressive.mcap 2 aggressive cracker_box sugar_box \
  tomato_soup_can mustard_bottle large_clamp
synth data/test/proc_seen_calm.mcap 21 calm procedural:0-4
synth data/test/proc_seen_aggressive.mcap 22 aggressive procedural:0-4
synth data/test/proc_unseen_calm.mcap 23 calm procedural:900-904
synth data/test/proc_unseen_aggressive.mcap 24 aggressive procedural:900-904
declare -A SETS=(
  [builtin]="data/test/test_heavy_calm.mcap data/test/test_heavy_aggressive.mcap"
  [proc_seen]="data/test/proc_seen_calm.mcap data/test/proc_seen_aggressive.mcap"
  [proc_unseen]="data/test/proc_unseen_calm.mcap data/test/proc_unseen_aggressive.mcap"
)
declare -A MODELS=(
  [shipped_generic5]=service/weights/lite.pt
  [per_object_cracker_box]=$OUT/per_object_cracker_box.pt
  [generic_procedural]=$OUT/generic_procedural.pt
  [generic_holdout_sugar_box]=$OUT/generic_holdout_sugar_box.pt
)
for m in "${!MODELS[@]}"; do
  for s in builtin proc_seen proc_unseen; do
    j="$OUT/eval__${m}__${s}.json"
    # shellcheck disable=SC2086
    [ -f "$j" ] || .venv/bin/vipose-eval ${SETS[$s]} --model "${MODELS[$m]}" \
      --methods fused --protocol paper --threads 1 --json "$j" --quiet > /dev/null
  done
done
exec .venv/bin/python - "$OUT" <<'PY'
import json, sys
from pathlib import Path

out = Path(sys.argv[1])
table = {}
for j in sorted(out.glob("eval__*__*.json")):
    _, model, tset = j.stem.split("__")
    d = json.loads(j.read_text())["protocols"]["paper"]["fused"]
    objs = d["objects"]
    by_obj: dict[str, list] = {}
    for key, v in objs.items():
        by_obj.setdefault(key.split("/", 1)[1], []).append(v)
    for obj, vs in sorted(by_obj.items()):
        n = sum(v["frames"] for v in vs)
        table.setdefault(model, {}).setdefault(tset, {})[obj] = {
            "add_auc": sum(v["add_auc"] * v["frames"] for v in vs) / n,
            "adds_auc": sum(v["adds_auc"] * v["frames"] for v in vs) / n,
            "reinits": sum(v["reinits"] for v in vs)}
    p = d["pooled"]
    table[model][tset]["pooled"] = {"add_auc": p["add_auc"], "adds_auc": p["adds_auc"],
                                    "reinits": p["reinits"]}
(out / "study.json").write_text(json.dumps(table, indent=2) + "\n")
print("| model | test set | object | ADD AUC | ADD-S AUC | re-inits |")
print("|---|---|---|---|---|---|")
for model in sorted(table):
    for tset in ("builtin", "proc_seen", "proc_unseen"):
        for obj, v in table[model].get(tset, {}).items():
            b = "**" if obj == "pooled" else ""
            print(f"| {model} | {tset} | {b}{obj}{b} | {b}{v['add_auc']:.1f}{b} | "
                  f"{b}{v['adds_auc']:.1f}{b} | {v['reinits']} |")
PY
