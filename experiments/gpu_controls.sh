#!/usr/bin/env bash
# One device call: the control arms of the credit share-out on one robot, every arm a process of
# its own on the one GPU at the same time (their learning does not depend on the others; the
# card's idle time between small kernels is shared out). Arms (ARMS, space-separated):
#   mappo      MAPPO
#   share      MB-Shapley's semivalue shared out on MAPPO's advantage (--credit-share-beta B; SHARE
#              gives its fields, default the reward part, --credit-bootstrap none)
#   share-full, share-reward  the share-out of the full value v(C), of its reward part
#   ctrl-cost  the same share-out of each agent's own control cost (--credit-control ctrl-cost)
#   noise      the share-out with φ permuted across states (--credit-control noise)
#   oracle     the share-out with v(C) from the simulator's own step (--credit-control oracle;
#              steps every sampled coalition, so give it TRAIN_S and compare at its env steps)
# As the device command, from the repo root (carry .whl, after bash ../shared/device/wheels.sh):
#   ENV=ant CALL_S=570 bash experiments/gpu_controls.sh
# CALL_S, MARGIN_S and MEM_FRACTION: experiments/device_call.sh.
# On a CPU, the 2 M-step proxy, one arm at a time (SCALE: run_figure.py's --scale, which sizes
# what the variables below leave unset, e.g. the proxy's rollouts of 16):
#   for a in mappo share ctrl-cost noise; do SCALE=proxy ARMS=$a NUM_ENVS=256 TOTAL_STEPS=2000000 \
#       MODEL_MB=512 SEEDS=6 BASE_SEED=3000 bash experiments/gpu_controls.sh; done
# Results: $OUT/controls_<env>_<arm><TAG>.json (run_figure.py files, figure "controls") and one
# log, $OUT/controls_<env><TAG>.log (the device returns at most 8 files a call).
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-experiments/results}
ENV=${ENV:-ant}
ARMS=${ARMS:-mappo share ctrl-cost noise}
SEEDS=${SEEDS:-8}
BASE_SEED=${BASE_SEED:-1000}
BETA=${BETA:-1.0}
SHARE=${SHARE-credit_share_beta=$BETA credit_bootstrap=none}  # the share-out of the controls (Ant: the reward part)
SET=${SET-solver_iterations=4 ls_iterations=4}  # SET= for the robot's own solver
NUM_ENVS=${NUM_ENVS:-1024}
TOTAL_STEPS=${TOTAL_STEPS:-10485760}
CHUNK=${CHUNK:-10}  # iterations per log point
MODEL_MB=${MODEL_MB:-8192}
TRAIN_S=${TRAIN_S:-}  # a cap: seconds of training after the compile, per process
SCALE=${SCALE:-}  # run_figure.py --scale (default: gpu on a GPU, else cpu)
TAG=${TAG:-}
. "$(dirname "$0")/device_call.sh"  # CALL_S, MARGIN_S, share_card, deadline_args
mkdir -p "$OUT"
NAME=$(echo "$TAG" | tr " /" "_-")  # a file name: no spaces or slashes
LOGS=$(mktemp -d)
command -v nvidia-smi > /dev/null && nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
n=$(echo $ARMS | wc -w)
share_card "$n"
arm_fields() {
    case $1 in
        mappo) echo "MAPPO|" ;;
        share) echo "MB-Shapley|$SHARE" ;;
        share-full) echo "MB-Shapley|credit_share_beta=$BETA" ;;
        share-reward) echo "MB-Shapley|credit_share_beta=$BETA credit_bootstrap=none" ;;
        ctrl-cost) echo "MB-Shapley|$SHARE credit_control=ctrl-cost" ;;
        noise) echo "MB-Shapley|$SHARE credit_control=noise" ;;
        oracle) echo "MB-Shapley|$SHARE credit_control=oracle" ;;
        *) echo "unknown arm $1" >&2; exit 2 ;;
    esac
}
for arm in $ARMS; do
    IFS='|' read -r method fields <<< "$(arm_fields $arm)"
    python3 experiments/run_figure.py --figure overall --record-as controls --env "$ENV" ${SCALE:+--scale "$SCALE"} \
        --methods "$method" --num-seeds "$SEEDS" --num-envs "$NUM_ENVS" --total-steps "$TOTAL_STEPS" \
        --model-minibatch-size "$MODEL_MB" --iterations-per-chunk "$CHUNK" \
        $(for kv in $SET $fields seed=$BASE_SEED; do echo --set "$kv"; done) \
        ${TRAIN_S:+--time-budget-s "$TRAIN_S"} \
        $(deadline_args) \
        --label-suffix " $arm$TAG base seed $BASE_SEED" \
        --out "$OUT/controls_${ENV}_${arm}$NAME.json" > "$LOGS/$arm.log" 2>&1 &
done
wait
for arm in $ARMS; do echo "== $arm"; cat "$LOGS/$arm.log"; done > "$OUT/controls_${ENV}$NAME.log"
for arm in $ARMS; do echo "== $arm"; grep -v "warp\|settotalmass" "$LOGS/$arm.log" | tail -4; done
