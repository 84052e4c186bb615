#!/usr/bin/env bash
# Run the GPU benchmarks in one device call (the device tool: carry [".whl"], and
# "benchmarks/baseline" for render_ab, ".carry" for train_loop_sim).
#   bash benchmarks/device_run.sh [sim] [render] [pipeline] [train] [expert] ...   (NAME:SECONDS
#   overrides one benchmark's time limit, e.g. sim:200)
#
# GPU compilation dominates these runs (the MJX step ~40 s per world count, a train step ~75 s, an
# expert episode > 140 s), and XLA compiles on the host's CPUs. So the call has two phases:
#   1. warm (WARM_S seconds, default 240; WARM_S=0 skips it): every selected benchmark at once,
#      in the background, with GPU memory allocated on demand; their timings are discarded (they
#      share the GPU) — the point is to fill JAX's persistent compilation cache in parallel;
#   2. timed: the benchmarks one after the other, alone on the GPU; their compilations are now
#      cache hits, so a "compile" figure from this phase is a cache load, not a compile.
# TIMED="name ..." restricts phase 2 to those entries, e.g. to warm everything in one call and time
# the rest in the next call on the same (still warm) machine, whose cache they then hit.
# Logs and JSON go to $WORK (default /tmp/bench_work) and are packed into $OUT/results.tgz (the
# device tool returns at most 8 files).
set -u
OUT=${OUT:-/tmp/bench_out}; WORK=${WORK:-/tmp/bench_work}; mkdir -p "$OUT" "$WORK"
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0.5
pack() { tar -czf "$OUT/results.tgz" -C "$WORK" . 2>/dev/null; }
trap pack EXIT
. benchmarks/device_setup.sh || exit 1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$WORK/gpu.txt"
python3 -c "import jax, flax, optax, orbax.checkpoint; print('jax', jax.__version__, 'flax', flax.__version__, jax.devices())" | tee -a "$WORK/gpu.txt"
python3 -c "import mujoco; print('mujoco', mujoco.__version__)" 2>/dev/null | tee -a "$WORK/gpu.txt"  # sims only
what=${*:-sim render pipeline train}
PEAKS="--peak-fp32 67 --peak-tf32 494 --peak-bf16 989"  # H100 dense TFLOP/s for the MFU columns
expand() {  # whole-word aliases: render_ab = the renderer and its baseline (same call), rollout_cb
  local w out=
  for w in $*; do case ${w%%:*} in
    render_ab) out+=" render_new render_base" ;;
    rollout_cb) out+=" rollout_cb_default rollout_cb_while" ;;
    *) out+=" $w" ;;
  esac; done
  echo $out
}
what=$(expand $what)

run() {  # name default_limit_s cmd...   (in $D, the phase's output folder)
  local name=$1 limit=${limit_override:-$2}; shift 2
  if [ "$PHASE" = warm ]; then  # the warm phase has one deadline for everything
    limit=$(( DEADLINE - $(date +%s) )); [ "$limit" -le 5 ] && { echo "=== warm $name skipped"; return; }
  fi
  echo "=== $PHASE $name ($(date +%T), limit ${limit}s): $*"
  timeout "$limit" "$@" > "$D/$name.log" 2>&1; echo "=== $PHASE $name rc=$? ($(date +%T))"
  [ "$PHASE" = timed ] && tail -n 25 "$D/$name.log"
}

# The pilot's dataset in data/study: carried (.carry/study_data.txz), or collected here by the
# expert with STUDY_COLLECT's sims.collect flags (default: benchmarks/study_data.env's).
. benchmarks/study_data.env
STUDY_COLLECT=${STUDY_COLLECT:-$STUDY_COLLECT_DEFAULT}
study_data() {
  [ -f data/study/CURRENT ] && return
  if [ -f .carry/study_data.txz ]; then mkdir -p data && tar -xf .carry/study_data.txz -C data
  else rm -rf data/study; run collect_study 300 python3 -m sims.collect $STUDY_COLLECT --no-progress --out data/study; fi
}

item() {  # one benchmark entry; D is its output folder
  local w=$1
  case $w in
  sim)      run sim 240 python3 benchmarks/sim_throughput.py --worlds 4096 16384 1024 64 1 --steps 50 --json "$D/sim.json" ;;
  # The same in two processes (their compilations run side by side in the warm phase).
  sim_big)  run sim_big 150 python3 benchmarks/sim_throughput.py --worlds 4096 16384 --steps 50 --json "$D/sim_big.json" ;;
  sim_small) run sim_small 150 python3 benchmarks/sim_throughput.py --worlds 1024 64 1 --steps 50 --json "$D/sim_small.json" ;;
  sim_ablate)  # where the time goes: solver iterations 4 vs the shipped 10; Triton GEMMs
            run sim_it4 90 python3 benchmarks/sim_throughput.py --worlds 4096 --steps 50 --image-size 0 --iterations 4 --json "$D/sim_it4.json"
            XLA_FLAGS=--xla_gpu_triton_gemm_any=true run sim_triton 90 python3 benchmarks/sim_throughput.py --worlds 4096 --steps 50 --image-size 0 --json "$D/sim_triton.json" ;;
  render)   run render 150 python3 benchmarks/render_throughput.py --scene real --worlds 1 64 1024 4096 --sizes 32 64 128 224 --json "$D/render.json" ;;
  # render_ab = render_new + render_base: the renderer against the previous one
  # (benchmarks/baseline/, carried) in the same call; the baseline runs from a copy of the tree
  # with its sims/render.py swapped in.
  render_new) run render_new 200 python3 benchmarks/render_throughput.py --scene real --worlds 4096 1024 --sizes 64 --repeats 5 --unroll 1 4 8 --profile /tmp/prof_$PHASE/render --json "$D/render_new.json" ;;
  render_base) if [ -f benchmarks/baseline/render_6ff8583.py ]; then
              local base=/tmp/base_tree  # the same path in both phases (cache keys)
              rm -rf "$base"; mkdir -p "$base"
              cp -r sims jaxact benchmarks "$base"/; cp benchmarks/baseline/render_6ff8583.py "$base/sims/render.py"
              (cd "$base" && PYTHONPATH="/tmp/site:$base" run render_base 130 python3 benchmarks/render_throughput.py --scene real --worlds 4096 1024 --sizes 64 --repeats 5 --unroll 1 4 --json "$D/render_base.json")
            else echo "render_base: benchmarks/baseline/render_6ff8583.py not carried"; fi ;;
  pipeline) run pipeline 120 python3 benchmarks/pipeline_throughput.py --json "$D/pipeline.json" ;;
  train)    run train 240 python3 benchmarks/train_throughput.py $PEAKS --json "$D/train.json" ;;
  train_resnet_bf16) run train_resnet_bf16 420 python3 benchmarks/train_throughput.py --config paper --variant resnet18 --precision bf16 --steps 10 --warmup 2 --breakdown --profile /tmp/prof_$PHASE/train $PEAKS --json "$D/train_resnet_bf16.json" ;;
  train_resnet_fp32) run train_resnet_fp32 420 python3 benchmarks/train_throughput.py --config paper --variant resnet18 --precision fp32 --steps 10 --warmup 2 --profile /tmp/prof_$PHASE/train $PEAKS --json "$D/train_resnet_fp32.json" ;;
  train_vit)    run train_vit 420 python3 benchmarks/train_throughput.py --config paper --variant vit --steps 10 --warmup 2 --profile /tmp/prof_$PHASE/train $PEAKS --json "$D/train_vit.json" ;;
  # Issue 15: t15_{base,fast,pool}_{resnet,vit,sim}_{bf16,tf32,fp32}: one train_throughput
  # variant per process, base = the pre-issue-15 paths (--baseline), fast = the new ones, pool =
  # fast with the stem's max-pool as shifted slices (JAXACT_MAX_POOL=slices); in the warm
  # phase they only compile (--compile-only). t15_prof_*: the same step profiled, with CUDA
  # command buffers off so every kernel names its HLO op (a different compile: its timing is
  # not the figure). t15_micro: attention and dropout paths alone.
  # The study's step at 64^2 against its global batch (the pilot's samples/s lever).
  t15_batch_sim|t15_batch_s16)  # the sim preset's ResNet18, or its stride-16 variant
            local v=sim-resnet18; [ "$w" = t15_batch_s16 ] && v=sim-s16
            local a=(--config sim --variant $v --precision bf16 --image 64 --batch-sizes ${T15_BATCHES:-128 256 512} --steps 20 --warmup 3 --no-cache $PEAKS --json "$D/$w.json")
            [ "$PHASE" = warm ] && a+=(--compile-only)
            run $w 300 python3 benchmarks/train_throughput.py "${a[@]}" ;;
  t15_micro) [ "$PHASE" = warm ] || run t15_micro 150 python3 benchmarks/speed_paths_micro.py --json "$D/t15_micro.json" ;;
  t15_*)    local spec=${w#t15_} prof= xla=
            [ "${spec#prof_}" != "$spec" ] && { prof=1; spec=${spec#prof_}; xla=--xla_gpu_enable_command_buffer=; }
            local tag=${spec%%_*} rest=${spec#*_}; local model=${rest%%_*} prec=${rest#*_}
            local a=(--precision "$prec" $PEAKS --json "$D/$w.json")
            [ "$tag" = base ] && a+=(--baseline)
            case $model in
              resnet) a+=(--config paper --variant resnet18) ;;
              vit)    a+=(--config paper --variant vit); [ "$tag" = base ] && a+=(--no-cache) ;;
              sim)    a+=(--config sim) ;;
            esac
            if [ -n "$prof" ]; then a+=(--steps 5 --warmup 1 --no-cache --profile /tmp/prof_$PHASE --profile-top 30)
            elif [ "$model$prec" = resnetbf16 ]; then a+=(--steps ${T15_LOSS_STEPS:-200} --warmup 3)
            else a+=(--steps ${T15_STEPS:-20} --warmup 3); fi
            local extra="T15_ARGS_${w#t15_}"; a+=(${!extra:-})  # e.g. T15_ARGS_fast_vit_bf16=--no-cache
            [ "$PHASE" = warm ] && a+=(--compile-only)
            local envs=()  # tag "pool": the fast paths with the slices max-pool (JAXACT_MAX_POOL)
            [ "$tag" = pool ] && envs+=(JAXACT_MAX_POOL=slices)
            # Never a blank XLA_FLAGS: XLA reads " " as a flag-file name and aborts (2026-12-24).
            local flags; flags=$(echo ${XLA_FLAGS:-} $xla)
            [ -n "$flags" ] && envs+=("XLA_FLAGS=$flags")
            run "$w" 300 env "${envs[@]}" python3 benchmarks/train_throughput.py "${a[@]}" ;;
  # The pilot's dataset, in the warm phase beside the compilations (a later study_job.sh call
  # on this still-warm machine finds it in data/study).
  collect_study) study_data ;;
  # Issue 15 item 2: the whole jaxact.train loop (sim preset, the carried pilot dataset
  # re-rendered at 64^2 on the device) against its step alone and the data alone, at the
  # study's batch and precision (TRAIN_LOOP_ARGS overrides).
  train_loop_sim) study_data
            if [ "$PHASE" = warm ]; then run train_loop_sim 200 python3 -m jaxact.train --preset sim --dataset data/study ${TRAIN_LOOP_ARGS:---batch-size 512 --precision bf16} --steps 2 --no-progress --out /tmp/warm_loop_$$
            else run train_loop_sim 240 python3 benchmarks/train_loop.py --steps 200 --log-every 20 --step-reps 50 --json "$D/train_loop_sim.json" -- --preset sim --dataset data/study ${TRAIN_LOOP_ARGS:---batch-size 512 --precision bf16}; fi ;;
  # Issue 13: policy-in-the-loop rollouts (random weights of the preset's architecture, 64^2
  # cameras through the training path, arm-shelf contacts on); env-only and render-only beside.
  rollout_sim)   run rollout_sim 300 python3 benchmarks/rollout_throughput.py --worlds 4096 --configs sim:chunk:10 sim:chunk:10@bf16 --steps ${ROLLOUT_STEPS:-100} --baselines --json "$D/rollout_sim.json" ;;
  rollout_ens)   run rollout_ens 300 python3 benchmarks/rollout_throughput.py --worlds 4096 --configs sim:ensemble --steps ${ROLLOUT_STEPS:-100} --json "$D/rollout_ens.json" ;;
  rollout_more)  run rollout_more 300 python3 benchmarks/rollout_throughput.py --worlds 4096 --configs quickstart:chunk:10 sim:chunk:50 --steps ${ROLLOUT_STEPS:-100} --json "$D/rollout_more.json" ;;
  rollout_scale) run rollout_scale 300 python3 benchmarks/rollout_throughput.py --worlds 1024 16384 --configs sim:chunk:10 --steps ${ROLLOUT_STEPS:-100} --json "$D/rollout_scale.json" ;;
  # One rollout program per process (so a warm phase compiles them side by side, `--compile-only`:
  # nothing runs there), at the study's inference precision (bf16):
  #   rollout_cb = rollout_cb_default + rollout_cb_while: sim:chunk:10 at 4096 worlds with the
  #     env-only, render-only and `parts` rows, with XLA's defaults and with CUDA-graph while
  #     loops and conditionals (XLA_FLAGS are per process and part of the cache's key). By
  #     default every trip of a data-dependent loop (MJX's solver and line search) and every
  #     `lax.cond` copies its predicate to the host and waits; +WHILE,+CONDITIONAL keeps them on
  #     the GPU.
  #   rollout_s16k: 16384 worlds; rollout_quick: the quickstart preset; rollout_c50: chunk:50.
  #   rollout_prof: rollout_cb_default's program traced once after its timed run (the GPU's
  #     busy time against the wall time, and the top kernels; the trace stays in /tmp).
  rollout_cb_default|rollout_cb_while|rollout_s16k|rollout_quick|rollout_c50|rollout_prof)
            local r=(python3 benchmarks/rollout_throughput.py --steps ${ROLLOUT_STEPS:-100} --json "$D/$w.json")
            case $w in
              rollout_cb_*) r+=(--worlds 4096 --configs sim:chunk:10@bf16 --baselines) ;;
              rollout_s16k) r+=(--worlds 16384 --configs sim:chunk:10@bf16) ;;
              rollout_quick) r+=(--worlds 4096 --configs quickstart:chunk:10@bf16) ;;
              rollout_c50) r+=(--worlds 4096 --configs sim:chunk:50@bf16) ;;
              rollout_prof) r+=(--worlds 4096 --configs sim:chunk:10@bf16 --profile /tmp/prof_$PHASE/rollout) ;;
            esac
            [ "$PHASE" = warm ] && r+=(--compile-only)
            local envs=()
            [ "$w" = rollout_cb_while ] && envs+=("XLA_FLAGS=${XLA_FLAGS:+$XLA_FLAGS }--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL")
            run $w 280 env "${envs[@]}" "${r[@]}" ;;
  # The study's evaluation cost (issue 13's target): 3 encodings x 2000 worlds to the
  # episode's end. The warm phase compiles them (cold: its log holds each compile time); the
  # timed run loads them from the cache.
  rollout_full) local a=(--full-episodes ${FULL_WORLDS:-2000} --encodings abs,eps,chunk --json "$D/rollout_full.json")
            [ "$PHASE" = warm ] && a+=(--compile-only)
            run rollout_full 300 python3 benchmarks/rollout_throughput.py "${a[@]}" ;;
  train_sim)    run train_sim 300 python3 benchmarks/train_throughput.py --config sim --steps 10 --warmup 2 --breakdown $PEAKS --json "$D/train_sim.json" ;;
  # 1024 ID + 1024 OOD layouts in two batches of 1024: the ID split's wall time includes the
  # compilation (or, after the warm phase, the cache load), the OOD split's is the rollout alone.
  expert)   run expert 400 python3 benchmarks/expert_throughput.py --success 1024 --batch 1024 --json "$D/expert.json" ;;
  # Issue 14: numpy / JAX-CPU / onnxruntime query latency on this host's CPUs (16 cores here),
  # 1 and 4 threads pinned; CPU-only, so it is not run in the warm phase.
  numpy_lat) [ "$PHASE" = warm ] || run numpy_lat 240 python3 benchmarks/numpy_latency.py --presets quickstart,sim,paper --threads 1,4 --reps 10 --json "$D/numpy_lat.json" ;;
  *) echo "unknown benchmark $w" ;;
  esac
}

WARM_S=${WARM_S:-240}
if [ "$WARM_S" -gt 0 ]; then
  PHASE=warm; D="$WORK/warm"; mkdir -p "$D"; DEADLINE=$(( $(date +%s) + WARM_S )); echo "=== warm phase, all at once, ${WARM_S}s ($(date +%T))"
  for it in $what; do
    ( XLA_PYTHON_CLIENT_PREALLOCATE=false item "${it%%:*}" ) &
  done
  wait; echo "=== warm phase done ($(date +%T)); cache: $(du -sh "$JAX_COMPILATION_CACHE_DIR" | cut -f1)"
fi
PHASE=timed; D="$WORK"
timed=${TIMED:-$what}  # TIMED="a b": time only these (the rest were only compiled into the cache)
timed=$(expand $timed)
for it in $timed; do w=${it%%:*}; limit_override=; [ "$w" != "$it" ] && limit_override=${it#*:}
  item "$w"; pack  # after each: a call cut at its limit still returns what finished
done
