#!/usr/bin/env bash
# One arm of issue 16's feedback experiment in device calls (the device tool: carry [".whl",
# "<the starting weights>.npz"]), back to back on one warm machine until it reports done:
#   FB_WEIGHTS=.carry/eps5000r96_s0_w17460.npz FB_CALL_S=570 bash benchmarks/feedback_job.sh \
#       --strategy expert --rounds 1 --episodes 256 ...     (the flags of python -m jaxact.feedback)
# The dataset the weights were trained on is collected here once (FB_COLLECT: sims.collect's
# flags, default the 96x96 pilot's, whose run re-rendered it at 96x96; the same recipe, not the
# same bytes on another GPU: feedback then splits its first 5000 episodes afresh, --split-base,
# which with the weights' seed gives their validation ids), then copied per arm: each arm
# grows its own copy (data/fb_<arm>: FB_ARM, default the strategy), never another's. Round 0's
# monitor runs beside the collection (`jaxact.feedback --monitor-only`), and the second arm
# reuses it (on a fresh machine from the first arm's feedback.tgz: FB_ROUND0=<it>, carried).
# feedback resumes step by step (probe parts, the append, training checkpoints, monitor parts),
# so a call cut by FB_CALL_S (SIGTERM: training checkpoints) is continued by the same command.
# Everything but checkpoints and parts is packed into $OUT/feedback.tgz.
set -u
JOB_T0=$(date +%s)
OUT=${OUT:-/tmp/feedback_out}; mkdir -p "$OUT"
. benchmarks/device_setup.sh || exit 1
cache_mark=$(mktemp)  # (for the programs compiled afresh: see pack)
: "${FB_WEIGHTS:?FB_WEIGHTS=<weights .npz> (python -m jaxact.checkpoint weights)}"
strategy=expert
prev=; for a in "$@"; do
  case $a in --strategy=*) strategy=${a#*=} ;; esac
  [ "$prev" = --strategy ] && strategy=$a; prev=$a
done
FB_COLLECT=${FB_COLLECT:---episodes 5000 --environments A,B --seed 0 --image-size 0 --render-size 64 --batch 2752}
base=${FB_DATASET:-data/study5000}
# FB_ARM names an arm other than its strategy (e.g. FB_ARM=none with --strategy uniform
# --episodes 0: the rounds' training alone), so that arms on one machine never share files.
arm=${FB_ARM:-$strategy}
fb_out=${FB_OUT:-/tmp/feedback_$arm}
# Round 0 (the starting weights on the monitor's layouts) is the same in every arm: the second
# arm starts from the first one's finished monitor batches. evaluate keeps them only where its
# configuration (the weights, the layouts' seed, episodes, execution) is the same, else reruns.
if [ ! -e "$fb_out/round_00" ]; then
  for m in /tmp/feedback_*/round_00/monitor; do
    [ -d "$m/parts" ] || continue
    mkdir -p "$fb_out/round_00" && cp -r "$m" "$fb_out/round_00/monitor" || exit 1
    echo "feedback_job: round 0's monitor batches copied from $m"; break
  done
fi
# On a fresh machine, FB_ROUND0=<an earlier arm's feedback.tgz> (carried) gives round 0 itself:
# its round.json is the record feedback resumes from, if it names the same starting weights.
if [ ! -e "$fb_out/round_00" ] && [ -n "${FB_ROUND0:-}" ]; then
  tmp0=$(mktemp -d) || exit 1
  tar -xzf "$FB_ROUND0" -C "$tmp0" --wildcards '*/round_00/*' 2>/dev/null
  rec=$(ls "$tmp0"/*/round_00/round.json 2>/dev/null | head -n 1)
  if [ -z "$rec" ] || ! python3 -c 'import json, os, sys; p = json.load(open(sys.argv[1]))["policy"]
sys.exit(os.path.realpath(p) != os.path.realpath(sys.argv[2]))' "$rec" "$FB_WEIGHTS"; then
    rm -rf "$tmp0"; echo "feedback_job: $FB_ROUND0 holds no round 0 of $FB_WEIGHTS"; exit 1
  fi
  mkdir -p "$fb_out" && mv "$(dirname "$rec")" "$fb_out/round_00" && rm -rf "$tmp0" || exit 1
  echo "feedback_job: round 0 taken from $FB_ROUND0"
fi
if [ ! -f "$base/CURRENT" ]; then
  t0=$(date +%s); rm -rf "$base"
  # The first arm's round-0 monitor (its rollout's compile, then 2 x 512 episodes) needs only
  # the weights: it runs beside the collection, both allocating GPU memory on demand.
  mon_pid=""
  if [ ! -e "$fb_out/round_00" ]; then
    export XLA_PYTHON_CLIENT_PREALLOCATE=false
    python3 -m jaxact.feedback --run "$FB_WEIGHTS" --out "$fb_out" --no-progress "$@" \
      --monitor-only > "$OUT/monitor0.log" 2>&1 &
    mon_pid=$!
  fi
  python3 -m sims.collect $FB_COLLECT --no-progress --out "$base" > "$OUT/collect.log" 2>&1
  [ -f "$base/CURRENT" ] || { tail -n 5 "$OUT/collect.log"; echo "feedback_job: collect failed"; exit 1; }
  echo "feedback_job: collected $base in $(( $(date +%s) - t0 )) s"
  if [ -n "$mon_pid" ]; then
    wait "$mon_pid"; echo "feedback_job: round 0's monitor beside it: rc $? at $(( $(date +%s) - t0 )) s"
  fi
  unset XLA_PYTHON_CLIENT_PREALLOCATE  # the rounds run alone, as before
fi
ds=data/fb_$arm
[ -f "$ds/CURRENT" ] || { rm -rf "$ds.tmp" && cp -r "$base" "$ds.tmp" && mv "$ds.tmp" "$ds"; } || exit 1
# (into feedback.log: at most 8 files come back, and the weights' parts are 3 of them)
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee -a "$OUT/feedback.log"
# FB_WEIGHTS_BACK=1: each round writes its weights before its monitor (--weights-out), and the
# newest come back as 15 MB parts (a returned file is at most 16 MiB, 64 MiB in all), even when
# the call is cut during the monitor: `cat round_RR_weights.npz.part* > w.npz` here.
weights_flag=(); [ -n "${FB_WEIGHTS_BACK:-}" ] && weights_flag=(--weights-out)
# Which programs this call compiled afresh (new entries of the persistent cache): on the H200
# a round's monitor after training took 169 s to its first batch in a new process, where the
# probe's program took 93 s; on CPU every process reuses one entry. The log tells which.
pack() {
  find "${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}" -newer "$cache_mark" -name 'jit_*' \
    -printf 'feedback_job: compiled afresh this call: %f (%s bytes)\n' 2>/dev/null \
    | sed 's/-[0-9a-f]\{64\}-cache//' | tee -a "$OUT/feedback.log"
  tar -czf "$OUT/feedback.tgz" --exclude='checkpoints' --exclude='parts' --exclude='weights.npz' \
    -C "$(dirname "$fb_out")" "$(basename "$fb_out")" 2>/dev/null
  w=$(ls "$fb_out"/round_*/weights.npz 2>/dev/null | tail -n 1)
  if [ -n "$w" ]; then
    r=$(basename "$(dirname "$w")")
    split -b 15M -d "$w" "$OUT/${r}_weights.npz.part" && sha256sum "$w" | tee -a "$OUT/feedback.log"
  fi
}
trap pack EXIT
left=$(( ${FB_CALL_S:-570} - ($(date +%s) - JOB_T0) ))
[ "$left" -gt 60 ] || { echo "feedback_job: only ${left} s of FB_CALL_S left"; exit 1; }
echo "feedback_job: jaxact.feedback on $ds for at most $left s"
# --foreground: the SIGTERM goes to python alone. Sent to the process group (timeout's
# default) it also stops XLA's ptxas subprocesses, and a compilation running then fails
# ("No candidates could be compiled", 2026-12-25) instead of finishing into the cache.
timeout --foreground -s TERM -k 20 "$left" python3 -m jaxact.feedback --run "$FB_WEIGHTS" --dataset "$ds" \
  --out "$fb_out" --no-progress ${weights_flag[@]+"${weights_flag[@]}"} "$@" 2>&1 | tee -a "$OUT/feedback.log" | grep -v "^W[0-9]"
echo "feedback_job: rc ${PIPESTATUS[0]} after $(( $(date +%s) - JOB_T0 )) s"
