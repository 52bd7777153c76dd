# Shared steps of one DAgger-style round (scripts/train_lite_v4.sh to v7): source
# this file, then call the functions. Every step is skipped when its output
# exists, so a round resumes where it stopped.
#
#   dagger_recordings DIR JOBS SPEC...      new 12 s training recordings in DIR, one per
#                                           SPEC "seed objects occlusion motion held"
#   dagger_rollouts OUT BASE JOBS REC...    the BASE tracker's own estimates (tracking
#                                           protocol, first 10 s) on each recording
#   dagger_link_rollouts OUT DIR            an earlier round's rollouts (DIR/*.npz)
#                                           into OUT/rollouts, as symbolic links
#   dagger_train OUT NAME BASE ARG...       the visual branch and head from BASE on
#                                           synthetic pairs and the recordings (RECS)
#                                           from those estimates; ARG: round-specific
#                                           vipose-train options; OBJECTS_EXTRA (an
#                                           array, optional): more --objects
#   dagger_average BASE NEW OUT             the mean of the two weights (a model soup)

dagger_recordings() {
  local dir=$1 jobs=$2
  shift 2
  mkdir -p "$dir"
  # xargs appends a SPEC's words: $0 seed, $1 objects, $2 occlusion, $3 motion, $4 held
  printf '%s\n' "$@" | DIR="$dir" xargs -P "$jobs" -L1 sh -c '
    f=$DIR/train_$0_$2_$3_m$4.mcap
    if [ ! -f "$f" ]; then
      .venv/bin/vipose-synth --out "$DIR/partial_$0.mcap" --objects "$1" \
        --seconds 12 --seed "$0" --occlusion "$2" --motion "$3" --moving "$4" --quiet
      mv "$DIR/partial_$0.mcap" "$f"
    fi
  '
}

dagger_rollouts() {
  local out=$1 base=$2 jobs=$3
  shift 3
  mkdir -p "$out/rollouts/partial"
  printf '%s\n' "$@" | xargs -P "$jobs" -I{} sh -c '
    n=$(basename "$1" .mcap)
    # written in partial/ first: a killed run leaves nothing a resume or training takes
    [ -f "$2/rollouts/$n.npz" ] || { .venv/bin/vipose-eval "$1" --model "$3" \
      --protocol tracking --methods vipose --threads 1 --quiet --max-frames 250 \
      --poses "$2/rollouts/partial/$n.npz" --json "$2/rollouts/$n.json" \
      > "$2/rollouts/$n.txt" && mv "$2/rollouts/partial/$n.npz" "$2/rollouts/$n.npz"; }
  ' _ {} "$out" "$base"
}

dagger_link_rollouts() {
  local out=$1 dir=$2 f
  for f in "$dir"/*.npz; do
    [ -e "$out/rollouts/$(basename "$f")" ] || ln -s "$(realpath "$f")" "$out/rollouts/"
  done
}

dagger_train() {
  local out=$1 name=$2 base=$3
  shift 3
  [ -f "$out/$name.pt" ] || .venv/bin/vipose-train --out "$out/$name.pt" --init "$base" \
    --objects cracker_box sugar_box tomato_soup_can mustard_bottle large_clamp procedural:0-399 \
    ${OBJECTS_EXTRA[@]+"${OBJECTS_EXTRA[@]}"} \
    --recordings "${RECS[@]}" --rollouts "$out"/rollouts/*.npz --rollout-prob 0.5 \
    --prior --recorded-perturb tracking --min-visible 0 --stage1-recorded-fraction 0.5 \
    --perturb tracking --occluder-prob 0.5 --stage2-epochs 0 "$@" \
    --epoch-samples 5000 --batch 32 --optimizer adam --lr-scale 0.1 \
    --threads "${THREADS:-2}" --workers 1 --val-pairs 256 --val-every 300 --fp16 \
    --json "$out/$name.train.json" --quiet
}

dagger_average() {
  [ -f "$3" ] || .venv/bin/python -m vipose.training.average "$1" "$2" \
    --weights 0.5 0.5 --out "$3" --fp16
}
