#!/usr/bin/env bash
# One device call of the MaMuJoCo task suite: for each task (robot:partition) of TASKS, each arm of
# ARMS, every (task, arm) a process of its own on the one GPU at the same time, SEEDS seeds
# vmapped per process at the gpu scale (run_figure.py --scale gpu: 10 M env steps per seed, 4096
# envs per seed; Ant 1024 envs and 10,485,760 steps), each robot on its own solver. Arms:
#   mappo         MAPPO
#   share         MB-Shapley's semivalue shared out on MAPPO's advantage, its fields SHARE
#                 (default the full value v(C), --credit-share-beta 1; the reward part, Ant's
#                 best: SHARE="credit_share_beta=1 credit_bootstrap=none")
#   ctrl-cost     the model-free control: each agent's own control cost shared out the same way
# The device returns at most 8 files a call: a call holds at most 7 (task, arm) processes (one
# results file each) and writes one log; more are refused before anything runs.
# As the device command, from the repo root (carry .whl, after the GPU wheels script):
#   TASKS="hopper:3x1 walker2d:2x3" CALL_S=570 bash experiments/gpu_suite.sh
# CALL_S, MARGIN_S and MEM_FRACTION: experiments/device_call.sh.
# Results: $OUT/suite_<env>_<partition>_<arm><TAG>.json (run_figure.py files, figure "suite") and
# one log naming the call's tasks, $OUT/suite_<env>_<partition>_<env>_<partition>...<TAG>.log (in
# file names a space is '_', '|' and other characters '-': humanoid 9|8 is suite_humanoid_9-8_...).
# Each run's label: "<method> <arm> <partition><TAG> base seed <BASE_SEED>". The table:
# experiments/readme_tables.py (RESULTS.md, "The MaMuJoCo suite").
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-experiments/results}
TASKS=${TASKS:-hopper:3x1}  # robot:partition, space-separated (partitions: mbca_jax.envs.PARTITIONS)
ARMS=${ARMS:-mappo share}
SEEDS=${SEEDS:-5}
BASE_SEED=${BASE_SEED:-2000}
SHARE=${SHARE-credit_share_beta=1.0}  # the share arm's fields (the full value)
SET=${SET:-}  # extra TrainConfig fields for every arm (default: each robot's own solver)
NUM_ENVS=${NUM_ENVS:-}  # envs per seed (default: the gpu scale's, 4096; Ant 1024)
TOTAL_STEPS=${TOTAL_STEPS:-}  # env steps per seed (default: the gpu scale's, 10 M; Ant 10,485,760)
CHUNK=${CHUNK:-10}  # iterations per log point
MODEL_MB=${MODEL_MB:-8192}
TRAIN_S=${TRAIN_S:-}  # a cap: seconds of training after the compile, per process
TAG=${TAG:-}
MAX_PROCS=7
name() { echo "$1" | tr ' ' _ | tr -c 'A-Za-z0-9._\n-' -; }  # a file name: spaces _, '|' and the like -
arm_fields() {
    case $1 in
        mappo) echo "MAPPO|" ;;
        share) echo "MB-Shapley|$SHARE" ;;
        ctrl-cost) echo "MB-Shapley|credit_share_beta=1.0 credit_control=ctrl-cost" ;;
        *) echo "unknown arm $1 (mappo, share, ctrl-cost)" >&2; return 1 ;;
    esac
}
n=0
for task in $TASKS; do
    case $task in
        *:?*) ;;
        *) echo "task $task: expected robot:partition, e.g. walker2d:2x3" >&2; exit 2 ;;
    esac
    for arm in $ARMS; do arm_fields "$arm" > /dev/null || exit 2; n=$((n + 1)); done
done
if [ "$n" -gt "$MAX_PROCS" ]; then
    echo "$n (task, arm) processes: the device returns 8 files a call, so at most $MAX_PROCS" \
        "results files and the log; split TASKS over several calls" >&2
    exit 2
fi
. "$(dirname "$0")/device_call.sh"  # CALL_S, MARGIN_S, share_card, deadline_args
mkdir -p "$OUT"
SUFFIX=$(name "$TAG")
LOGS=$(mktemp -d)
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null
share_card "$n"
for task in $TASKS; do
    env=${task%%:*}
    part=${task#*:}
    for arm in $ARMS; do
        IFS='|' read -r method fields <<< "$(arm_fields "$arm")"
        file="suite_${env}_$(name "$part")_${arm}$SUFFIX"
        python3 experiments/run_figure.py --figure overall --record-as suite --scale gpu \
            --env "$env" --methods "$method" --num-seeds "$SEEDS" \
            ${NUM_ENVS:+--num-envs "$NUM_ENVS"} ${TOTAL_STEPS:+--total-steps "$TOTAL_STEPS"} \
            --model-minibatch-size "$MODEL_MB" --iterations-per-chunk "$CHUNK" \
            $(for kv in "partition=$part" $SET $fields "seed=$BASE_SEED"; do echo --set "$kv"; done) \
            ${TRAIN_S:+--time-budget-s "$TRAIN_S"} \
            $(deadline_args) \
            --label-suffix " $arm $part$TAG base seed $BASE_SEED" \
            --out "$OUT/$file.json" > "$LOGS/$file.log" 2>&1 &
    done
done
wait
LOG="$OUT/suite_$(name "$(echo $TASKS | tr ' :' '_')")$SUFFIX.log"
for f in "$LOGS"/*.log; do echo "== $(basename "$f" .log)"; cat "$f"; done > "$LOG"
for f in "$LOGS"/*.log; do echo "== $(basename "$f" .log)"; grep -v "warp\|settotalmass" "$f" | tail -3; done
