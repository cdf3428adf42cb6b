# Sourced by the device scripts that run several training processes on one GPU at once
# (gpu_suite.sh, gpu_controls.sh): the call's time limit and the card's memory.
#   CALL_S    the seconds this call has left (the device's limit less what ran before): every
#             process stops training MARGIN_S before then, compiles included, and writes its
#             file. CALL_S keeps a call's files: a process the device stops at its limit writes
#             nothing, and TRAIN_S alone counts from the compile's end, which a heavy robot
#             reaches late.
#   MARGIN_S  for the last chunk, the results files and the log (default 60)
#   MEM_FRACTION  each process's cap on GPU memory (default 0.9 / the number of processes)
CALL_S=${CALL_S:-}
MARGIN_S=${MARGIN_S:-60}
if [ -n "$CALL_S" ] && [ "$CALL_S" -le "$MARGIN_S" ]; then
    echo "CALL_S=$CALL_S leaves no training time after MARGIN_S=$MARGIN_S" >&2
    exit 2
fi

# share_card N: N processes share the card. Each takes GPU memory as it needs it, MEM_FRACTION
# its cap, so that one needing more than an equal share (a humanoid's model) still fits beside
# lighter ones (XLA_PYTHON_CLIENT_PREALLOCATE=true: each takes its whole share at its start).
share_card() {
    export XLA_PYTHON_CLIENT_MEM_FRACTION=${MEM_FRACTION:-$(python3 -c "print(round(0.9 / $1, 3))")}
    export XLA_PYTHON_CLIENT_PREALLOCATE=${XLA_PYTHON_CLIENT_PREALLOCATE:-false}
}

# deadline_args: run_figure.py's --deadline-s for a process started now (nothing without CALL_S).
deadline_args() {
    if [ -n "$CALL_S" ]; then echo --deadline-s "$((CALL_S - MARGIN_S - SECONDS))"; fi
}
