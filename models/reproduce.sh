#!/usr/bin/env bash
# Rebuilds every shipped model under models/ and the evaluation figures of models/README.md.
# Usage (from the repository root): models/reproduce.sh [DATA_DIR] [WORK_DIR]
#   DATA_DIR: folder holding tt-aarinkhadpe/ and jugglebot-throws/ (default ../shared/data)
#   WORK_DIR: scratch for simulated data, cross-validation models and eval JSON (default /tmp/balltraj-models)
# Deterministic: the same data and seeds give the same weights (the `created` date aside).
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${1:-../shared/data}
WORK=${2:-/tmp/balltraj-models}
mkdir -p "$WORK"
cargo build --release -q -p balltraj-server -p balltraj-client
TRAIN="target/release/balltraj-server train --quiet"
SIM="target/release/balltraj simulate"

# --- table_tennis: real flights; shipped model trains on cv folds 0-3, fold 4 is held out.
$TRAIN --ball table_tennis --data "$DATA/tt-aarinkhadpe" --hold-out-fold 4 --seed 1 \
  --trained-on "real table-tennis shots (tt-aarinkhadpe, 125 Hz), cv folds 0-3; fold 4 held out" \
  --out models/table_tennis/1 --eval-json "$WORK/table_tennis.json" | tee "$WORK/table_tennis.txt"
# 5-fold cross-validation (train on four folds, evaluate on the fifth).
for k in 0 1 2 3 4; do
  $TRAIN --ball table_tennis --data "$DATA/tt-aarinkhadpe" --hold-out-fold $k --seed 1 \
    --out "$WORK/cv/table_tennis/$k" --eval-json "$WORK/tt-cv$k.json" > "$WORK/tt-cv$k.txt"
done
# Accuracy against the number of training flights (fold 4 held out).
for n in 10 30 90; do
  $TRAIN --ball table_tennis --data "$DATA/tt-aarinkhadpe" --hold-out-fold 4 --seed 1 --max-flights $n \
    --min-flights 5 --out "$WORK/curve/table_tennis/$n" --eval-json "$WORK/tt-n$n.json" > "$WORK/tt-n$n.txt"
done
# Do simulated flights help the real table-tennis model? (same held-out fold 4)
$SIM --ball table_tennis --count 120 --seed 11 --rate 125 --out "$WORK/sim/table_tennis-train" > /dev/null
$TRAIN --ball table_tennis --data "$DATA/tt-aarinkhadpe" --data "$WORK/sim/table_tennis-train" --hold-out-fold 4 \
  --seed 1 --out "$WORK/mix/table_tennis" --eval-json "$WORK/tt-mix.json" > "$WORK/tt-mix.txt"

# --- throw: real robot throws; sessions 3, 4, 7 train, session 8 is held out.
$TRAIN --ball throw --data "$DATA/jugglebot-throws" --hold-out-session session8 --seed 1 --stride 3 \
  --trained-on "real robot throws (jugglebot-throws, 300 Hz motion capture), sessions 3, 4, 7; session 8 held out" \
  --out models/throw/1 --eval-json "$WORK/throw.json" | tee "$WORK/throw.txt"

# --- badminton, tennis, pickleball, volleyball: simulated flights only (no real recordings are available to us).
# Their [bounce] tables are the catalogue's constants (predictor/src/physics/balls.rs), written by hand;
# training writes none, so each is kept from the model file and put back after training.
for ball in badminton tennis pickleball volleyball; do
  $SIM --ball $ball --count 120 --seed 1 --out "$WORK/sim/$ball-train" > /dev/null
  $SIM --ball $ball --count 60 --seed 2 --out "$WORK/sim/$ball-test" > /dev/null
  sed -n '/^# The served bounce/,/^drag_k = /p' models/$ball/1/model.toml > "$WORK/$ball-bounce.toml"
  $TRAIN --ball $ball --data "$WORK/sim/$ball-train" --eval-data "$WORK/sim/$ball-test" --seed 1 --stride 2 \
    --trained-on "SIMULATED flights only (balltraj simulate --ball $ball --count 120 --seed 1: 200 Hz, 2 mm noise, 1% dropped frames); no real $ball recordings" \
    --out models/$ball/1 --eval-json "$WORK/$ball.json" | tee "$WORK/$ball.txt"
  { echo; cat "$WORK/$ball-bounce.toml"; } >> models/$ball/1/model.toml
done
# Physics priors of the simulated balls (ninth stop): Magnus and drag mean and spread from fits of
# their whole pre-bounce training flights, written into [constants]; then the fit window, chosen by
# `calibrate-auto --folds <groups> --physics-grid physics_window=25,40,60,80,120,200` below (every
# held-out group chose 200, as all flights did): written by hand as `physics_window = 200`.
for ball in badminton tennis pickleball volleyball; do
  target/release/balltraj calibrate-auto --model models/$ball/1 --data "$WORK/sim/$ball-train" \
    --physics-priors --write | tee "$WORK/$ball-physics-priors.txt"
  sed -i '/^drag_prior_std = /a physics_window = 200' models/$ball/1/model.toml
done
# [auto] of the simulated balls: priors from the training flights in 4 groups of 30 (recording index
# mod 4), the seed's cross-fitted (each group scored by an MLP trained on the other three). With the
# calibrated physics fit, auto answers with physics at every look-ahead on all three.
for ball in badminton tennis pickleball volleyball; do
  { echo "recording,cv_fold"; i=0
    for f in $(ls "$WORK/sim/$ball-train/recordings" | sort); do echo "$f,$((i % 4))"; i=$((i + 1)); done
  } > "$WORK/$ball-groups.csv"
  for k in 0 1 2 3; do
    sub="$WORK/sub/$ball-not$k"; rm -rf "$sub"; mkdir -p "$sub/recordings"
    cp "$WORK/sim/$ball-train/dataset.toml" "$sub/"
    i=0
    for f in $(ls "$WORK/sim/$ball-train/recordings" | sort); do
      [ $((i % 4)) -ne $k ] && ln -s "$WORK/sim/$ball-train/recordings/$f" "$sub/recordings/$f"
      i=$((i + 1))
    done
    $TRAIN --ball $ball --data "$sub" --out "$WORK/seedmodels/$ball/$k" --seed 1 --stride 2 > /dev/null
  done
  target/release/balltraj calibrate-auto --model models/$ball/1 --data "$WORK/sim/$ball-train" \
    --folds "$WORK/$ball-groups.csv" --fold-column cv_fold \
    --physics-grid physics_window=25,40,60,80,120,200 | tee "$WORK/$ball-physics-window.txt"
  target/release/balltraj calibrate-auto --model models/$ball/1 --data "$WORK/sim/$ball-train" \
    --folds "$WORK/$ball-groups.csv" --fold-column cv_fold --seed-models "$WORK/seedmodels/$ball" --write \
    | tee "$WORK/$ball-auto.txt"
done
# Landing uncertainty scales (twelfth stop): the physics fit's stated landing spread calibrated on
# each model's training flights only, so that 90 % of their landings fall inside the stated 90 %
# ellipse (the recorded truth's own noise: 2 mm for the simulator and table tennis, 0 for motion
# capture). The training flights of the real sets: table-tennis folds 0-3 (shot_0138, in no fold,
# left out), throw sessions 3, 4, 7.
# A data-set folder holding a data set's dataset.toml (and surface.csv) and links to some of its
# recordings: subset DEST SRC RECORDING...
subset() {
  local dest=$1 src=$2
  shift 2
  rm -rf "$dest"
  mkdir -p "$dest/recordings"
  cp "$src/dataset.toml" "$dest/"
  if [ -f "$src/surface.csv" ]; then cp "$src/surface.csv" "$dest/"; fi
  for f in "$@"; do
    ln -s "$(realpath "$f")" "$dest/recordings/$(basename "$f")"
  done
}
# The table-tennis shots of the cv folds matching an awk pattern.
tt_shots() {
  awk -F, 'NR > 1 && $4 ~ /^'"$1"'$/ {print $1}' "$DATA/tt-aarinkhadpe/shot_index.csv" |
    sed "s#^#$DATA/tt-aarinkhadpe/recordings/#; s#\$#.csv#"
}
# shellcheck disable=SC2046 # one recording path per word
subset "$WORK/tt-train" "$DATA/tt-aarinkhadpe" $(tt_shots '[0-3]')
subset "$WORK/throw-train" "$DATA/jugglebot-throws" "$DATA"/jugglebot-throws/recordings/session[347]_*.csv
# (Twentieth stop: the throws and the simulated balls also score crossings of planes above the
# landing and fit the model error term with the scale. Twenty-first stop: table tennis too, and the
# balls that rise again after their bounce also fit the scale of the fits after it on their rising
# crossings; table tennis's correction stages then relearn their spreads alone, kernels kept.)
# (Twenty-third stop: with --time-spread the same commands also fit and write the stated crossing
# time's spread, time_uncertainty_scale, time_model_error and, where the fits after the bounce
# have a scale of their own, time_uncertainty_scale_after_bounce, and the time's intervals at 50 /
# 75 / 90 / 95 / 99 %, time_half_widths (and _after_bounce); every other value came out the same.)
# (Twenty-second stop: the same commands also write each model's ellipses at 50 / 75 / 90 / 95 /
# 99 %, ellipse_mahalanobis2 and ellipse_mahalanobis2_after_bounce, measured on the same crossings;
# the rebound-correction --spreads-only and rebound-spread commands write the carried flight's,
# [bounce] rebound_ellipse_mahalanobis2.)
# (Twenty-sixth stop: the table-tennis fit weighs a shot's first 4 frames 0.1 along the flight and
# upward, launch_frames and launch_frame_weight in [constants], chosen by the report-only grid
# below and written by hand; then the physics priors, the bounce map and [auto] relearned, DIR/k of
# --seed-models trained on folds 0-3 but k (README, "Table tennis: cross-fitted seed priors"), and
# the uncertainty and correction lines below rerun. The bounce's restitution and friction kept.)
target/release/balltraj calibrate-auto --model models/table_tennis/1 --data "$WORK/tt-train" \
  --folds "$DATA/tt-aarinkhadpe/shot_index.csv" --fold-column cv_fold \
  --physics-grid launch_frames=0,2,3,4,6 --physics-grid launch_frame_weight=0.03,0.1,0.3 \
  | tee "$WORK/table_tennis-launch-grid.txt"
target/release/balltraj calibrate-auto --model models/table_tennis/1 --data "$WORK/tt-train" \
  --physics-priors --write
target/release/balltraj bounce-map --data "$DATA/tt-aarinkhadpe" --model models/table_tennis/1 \
  --folds 0,1,2,3 --observe 20 --lambda 0.001 --method physics --write
for k in 0 1 2 3; do
  # shellcheck disable=SC2046 # one recording path per word
  subset "$WORK/tt-not$k" "$DATA/tt-aarinkhadpe" $(tt_shots "[0-3]" | grep -v -F -f <(tt_shots "$k"))
  $TRAIN --ball table_tennis --data "$WORK/tt-not$k" --out "$WORK/cf/$k" --seed 1 > /dev/null
done
target/release/balltraj calibrate-auto --model models/table_tennis/1 --data "$WORK/tt-train" \
  --folds "$DATA/tt-aarinkhadpe/shot_index.csv" --fold-column cv_fold --margins 0.5,0.6,0.7,0.8,0.9,1 \
  --seed-models "$WORK/cf" --write
target/release/balltraj calibrate-auto --model models/table_tennis/1 --data "$WORK/tt-train" \
  --folds "$DATA/tt-aarinkhadpe/shot_index.csv" --uncertainty --truth-noise-mm 2 \
  --plane-fractions 0.25,0.5,0.75 --model-error --after-bounce-fractions 0.25,0.5,0.75 --time-spread --write
# (Twenty-fourth stop: the correction stages relearned whole, with the crossing time's part of
# each; the 20- and 30-point kernels and spreads came out the same, the 40-point stage is now
# learned from the 125 shots the chain crosses there since the nineteenth stop, not 123. Then the
# spreads-only line with that stage's setting rewrites the carried flight's ellipses.)
# (Twenty-fifth stop: the same two commands learn each stage's place spread at the crossing time its
# time part moves the crossing to, and its time_spread_scale; the kernels and time parts came out
# the same.)
target/release/balltraj rebound-correction --data "$DATA/tt-aarinkhadpe" --model models/table_tennis/1 \
  --folds 0,1,2,3 --observe 20 --stages 30,40 --crossing-z 0.25 --method physics --write
target/release/balltraj rebound-correction --data "$DATA/tt-aarinkhadpe" --model models/table_tennis/1 \
  --folds 0,1,2,3 --observe 20 --stages 30,40 --crossing-z 0.25 --method physics \
  --spreads-only 0.7:0:0.1:plain:1.5,0.35:1:1:robust:1,1:0:0.1:plain:2 --write
target/release/balltraj calibrate-auto --model models/throw/1 --data "$WORK/throw-train" \
  --group-by session --uncertainty --truth-noise-mm 0 --plane-fractions 0.25,0.5,0.75 --model-error --time-spread --write
target/release/balltraj calibrate-auto --model models/badminton/1 --data "$WORK/sim/badminton-train" \
  --uncertainty --truth-noise-mm 2 --plane-fractions 0.25,0.5,0.75 --model-error --time-spread --write
for ball in tennis pickleball volleyball; do
  target/release/balltraj calibrate-auto --model models/$ball/1 --data "$WORK/sim/$ball-train" \
    --uncertainty --truth-noise-mm 2 --plane-fractions 0.25,0.5,0.75 --model-error \
    --after-bounce-fractions 0.25,0.5,0.75 --time-spread --write
done
# The stated spread after the bounce (fourteenth stop): the physics fit's spread carried through
# the bounce, times a factor, plus a rebound-velocity residual, learned on the training flights
# (observed 40, 60, 80 and 100 points, pooled) so that 90 % of their crossings of 0.25 m fall inside
# the stated 90 % ellipse. The shuttle never rises back to 0.25 m: badminton keeps the fit's spread.
# (Twenty-fifth stop: the same command also writes rebound_time_spread_scale, learned on the same
# crossings' times; the place spread came out the same.)
for ball in tennis pickleball volleyball; do
  target/release/balltraj rebound-spread --data "$WORK/sim/$ball-train" --model models/$ball/1 \
    --observe 40,60,80,100 --crossing-z 0.25 --method auto --truth-noise-mm 2 --write
done
sed -i 's#--data '"$WORK"'/sim/#--data <WORK>/sim/#' models/tennis/1/model.toml models/pickleball/1/model.toml models/volleyball/1/model.toml
# Models of the ball's physics alone (seventeenth stop; nothing here ships): the catalogue's
# throw and table-tennis balls with no recordings, then their physics priors and [auto] calibrated on
# the shipped models' training flights (no MLP). Scored through the server on the held-out throws
# session 8 and table-tennis fold 4 with `balltraj replay --method auto` (top-level README, "A ball
# nobody has recorded").
PHYS="$WORK/physics-only"
rm -rf "$PHYS"
target/release/balltraj-server physics-model --ball throw --like throw --position-std 0.0005 --out "$PHYS/none/throw/1"
target/release/balltraj-server physics-model --ball table_tennis --like table_tennis --out "$PHYS/none/table_tennis/1"
cp -r "$PHYS/none" "$PHYS/calibrated"
target/release/balltraj calibrate-auto --model "$PHYS/calibrated/throw/1" --data "$WORK/throw-train" --physics-priors --write
target/release/balltraj calibrate-auto --model "$PHYS/calibrated/throw/1" --data "$WORK/throw-train" --group-by session --write
target/release/balltraj calibrate-auto --model "$PHYS/calibrated/table_tennis/1" --data "$WORK/tt-train" --physics-priors --write
target/release/balltraj calibrate-auto --model "$PHYS/calibrated/table_tennis/1" --data "$WORK/tt-train" \
  --folds "$DATA/tt-aarinkhadpe/shot_index.csv" --fold-column cv_fold --write
# shellcheck disable=SC2046 # one recording path per word
subset "$WORK/tt-fold4" "$DATA/tt-aarinkhadpe" $(tt_shots 4)
subset "$WORK/throw-session8" "$DATA/jugglebot-throws" "$DATA"/jugglebot-throws/recordings/session8_*.csv
for reg in none calibrated; do
  target/release/balltraj-server --registry "$PHYS/$reg" --listen 127.0.0.1:50091 --metrics-listen 127.0.0.1:0 &
  server=$!
  sleep 2
  for set in throw-session8 tt-fold4; do
    target/release/balltraj replay --server http://127.0.0.1:50091 --data "$WORK/$set" --speed max \
      --method auto --json > "$WORK/physics-only-$reg-$set.json"
  done
  kill "$server"
  wait "$server" || true
done
echo "done: models/ rebuilt; evaluation JSON and logs in $WORK"
