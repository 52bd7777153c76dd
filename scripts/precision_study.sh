#!/usr/bin/env bash
# float32 against bfloat16 on four more test recordings than scripts/eval.sh's:
# heavy occlusion, the five built-in objects, seeds 3-6 (calm, aggressive, calm,
# aggressive; training uses seeds 1000+), 20 s each, made if missing. Runs
# vipose-eval with both precisions (VIPose and visual-only, 1 torch thread) and
# prints pooled and per-track ADD AUC. Output: out/precision/eval_<precision>.json.
# About 12 minutes on 2 cores.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
mkdir -p data/test_seeds out/precision
recs=()
for spec in "3 calm" "4 aggressive" "5 calm" "6 aggressive"; do
  set -- $spec
  f="data/test_seeds/heavy_$2_s$1.mcap"
  [ -f "$f" ] || .venv/bin/vipose-synth --out "$f" --seed "$1" --occlusion heavy \
    --motion "$2" --seconds 20 --quiet
  recs+=("$f")
done
for p in float32 bfloat16; do
  .venv/bin/vipose-eval "${recs[@]}" --methods fused visual --protocol paper --threads 1 --quiet \
    --precision "$p" --json "out/precision/eval_$p.json" > "out/precision/eval_$p.txt"
done
.venv/bin/python - <<'PY'
import json, statistics
a, b = (json.load(open(f"out/precision/eval_{p}.json"))["protocols"]["paper"] for p in ("float32", "bfloat16"))
for m in ("fused", "visual"):
    pa, pb = a[m]["pooled"], b[m]["pooled"]
    print(f"{m}: ADD {pa['add_auc']:.2f} -> {pb['add_auc']:.2f}, ADD-S {pa['adds_auc']:.2f} -> "
          f"{pb['adds_auc']:.2f}, re-inits {pa['reinits']} -> {pb['reinits']}")
    d = {k: b[m]["objects"][k]["add_auc"] - v["add_auc"] for k, v in a[m]["objects"].items()}
    for k, v in sorted(d.items(), key=lambda kv: kv[1]):
        if abs(v) >= 1.0:
            print(f"  {k:40s} {v:+6.2f}")
    print(f"  per-track change: median {statistics.median(d.values()):+.2f}; "
          f"{sum(abs(v) < 1 for v in d.values())} of {len(d)} tracks within 1 point")
PY
