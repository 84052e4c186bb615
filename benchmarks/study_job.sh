#!/usr/bin/env bash
# One paper-study stage as one device call (the device tool: carry [".whl", ".carry"]).
#   STUDY_DATA=.carry/study_data.txz bash benchmarks/study_job.sh --encoding eps --seed 0 \
#       --dataset data/study ...            (the flags of `paper_study.py stage`)
#   STUDY_CALL_S=580 bash benchmarks/study_job.sh ...   (the stage's deadline: 580 s after this
#       job began, install and collection counted; STUDY_EVAL_S=M also stops training M s
#       before that deadline)
#   bash benchmarks/study_job.sh ...   (no data/study here: collected on the device with
#       benchmarks/study_data.env's flags, or STUDY_COLLECT="..." for others, into
#       STUDY_DATASET=data/NAME where they differ)
# Installs the carried wheels and registers the checkout's entry points (device_setup.sh),
# unpacks the carried dataset, runs the stage, and packs everything but the checkpoints into
# $OUT/study.tgz (JSON, logs, plots). A GPU host without limits runs the same stages in a loop:
# `python benchmarks/paper_study.py run ...`.
set -u
JOB_T0=$(date +%s)
OUT=${OUT:-/tmp/study_out}; mkdir -p "$OUT"
STUDY_OUT=${STUDY_OUT:-/tmp/paper_study}
. benchmarks/device_setup.sh || exit 1
# The dataset: carried (STUDY_DATA, a tar of data/study), already here (a warm machine), or
# collected here by the expert with STUDY_COLLECT's sims.collect flags (default:
# benchmarks/study_data.env's), which leaves the carry's 64 MiB to wheels and a checkpoint.
. benchmarks/study_data.env
STUDY_COLLECT=${STUDY_COLLECT:-$STUDY_COLLECT_DEFAULT}
# STUDY_DATASET: where the collected dataset goes (default data/study; another path for another
# recipe, e.g. more episodes, so a warm machine keeps both; pass the same path as --dataset).
ds=${STUDY_DATASET:-data/study}
if [ -n "${STUDY_DATA:-}" ]; then mkdir -p data && tar -xf "$STUDY_DATA" -C data || exit 1
elif [ ! -f "$ds/CURRENT" ]; then
  t0=$(date +%s); rm -rf "$ds"
  # STUDY_PRECOMPILE=DIR or .tar (a few episodes of the same recipe, e.g. collected on a CPU
  # with benchmarks/study_data.env's flags and --episodes 4): the stage's training programs
  # compile from it into the cache while the collection runs (`paper_study.py stage
  # --precompile-on`), instead of after it; both allocate GPU memory on demand meanwhile.
  pc_pid=""
  if [ -n "${STUDY_PRECOMPILE:-}" ]; then
    pc=$STUDY_PRECOMPILE
    if [ -f "$pc" ]; then mkdir -p /tmp/precompile_data && tar -xf "$pc" -C /tmp/precompile_data \
      && pc=/tmp/precompile_data/$(tar -tf "$pc" | head -n 1 | cut -d/ -f1); fi
    export XLA_PYTHON_CLIENT_PREALLOCATE=false
    python3 benchmarks/paper_study.py stage "$@" --precompile-on "$pc" \
      > "$OUT/precompile.log" 2>&1 &
    pc_pid=$!
  fi
  python3 -m sims.collect $STUDY_COLLECT --no-progress --out "$ds" 2>&1 | tee "$OUT/collect.log" | tail -n 3
  [ -f "$ds/CURRENT" ] || { echo "study_job: collect failed (see $OUT/collect.log)"; exit 1; }
  echo "study_job: collected $ds in $(( $(date +%s) - t0 )) s"
  if [ -n "$pc_pid" ]; then
    wait "$pc_pid"; echo "study_job: precompile rc $? at $(( $(date +%s) - t0 )) s:"; tail -n 1 "$OUT/precompile.log"
  fi
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
python3 -c "import jax, flax, mujoco; print('jax', jax.__version__, 'flax', flax.__version__, 'mujoco', mujoco.__version__, jax.devices())" | tee -a "$OUT/gpu.txt"
# STUDY_WEIGHTS_BACK=1: the stage writes the last step's weights (bfloat16, optimizer state left
# out) to $WEIGHTS as soon as training ends, before its evaluations, and skips its ~42 MB export
# (over the 16 MiB a returned file may be; `python -m jaxact.export --checkpoint w.npz` remakes
# it here); they come back in $OUT as 15 MB parts even when the call's timeout stops the job
# mid-evaluation (the exit trap splits them): `cat weights.npz.part* > w.npz` here, then carry
# it and `--train-arg=--init-from=w.npz` continues on a fresh machine.
WEIGHTS=/tmp/weights.npz
weights_flags=()
if [ -n "${STUDY_WEIGHTS_BACK:-}" ]; then rm -f "$WEIGHTS"; weights_flags=(--weights-out "$WEIGHTS" --no-export); fi
pack() {
  tar -czf "$OUT/study.tgz" --exclude='checkpoints' --exclude='parts' -C "$STUDY_OUT" . 2>/dev/null
  if [ -f "$WEIGHTS" ] && ! ls "$OUT"/weights.npz.part* >/dev/null 2>&1; then
    split -b 15M -d "$WEIGHTS" "$OUT/weights.npz.part" && sha256sum "$WEIGHTS" | tee -a "$OUT/stage.log"
  fi
}
trap pack EXIT TERM
# STUDY_CALL_S=N: the whole job must end N s after it began (the device call's limit): the
# stage's --deadline-s becomes what is left of it after the install and the collection (a
# --deadline-s given as a flag counts from the stage's own start, after those).
deadline=()
if [ -n "${STUDY_CALL_S:-}" ]; then
  left=$(( STUDY_CALL_S - ($(date +%s) - JOB_T0) ))
  [ "$left" -gt 60 ] || { echo "study_job: only ${left} s of STUDY_CALL_S=${STUDY_CALL_S} left for the stage"; exit 1; }
  echo "study_job: the stage gets --deadline-s $left (STUDY_CALL_S=$STUDY_CALL_S)"
  deadline=(--deadline-s "$left")
  # STUDY_EVAL_S=M: training stops M s before that deadline (what the final evaluations need)
  if [ -n "${STUDY_EVAL_S:-}" ]; then
    echo "study_job: and --train-budget-s $(( left - STUDY_EVAL_S )) (STUDY_EVAL_S=$STUDY_EVAL_S)"
    deadline+=(--train-budget-s "$(( left - STUDY_EVAL_S ))")
  fi
fi
python3 benchmarks/paper_study.py stage --out "$STUDY_OUT" "$@" "${deadline[@]}" "${weights_flags[@]}" 2>&1 | tee "$OUT/stage.log"
# How big this machine's compiled programs are (could a later call carry them instead of
# compiling again? The cache only hits on the same GPU model, jax and flags).
{ echo "study_job: compilation cache $(du -sh "$JAX_COMPILATION_CACHE_DIR" 2>/dev/null | cut -f1), largest:"
  ls -lS "$JAX_COMPILATION_CACHE_DIR" 2>/dev/null | sed -n 2,8p; } | tee -a "$OUT/stage.log"
