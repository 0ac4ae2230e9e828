#!/usr/bin/env bash
# One unattended GPU session of grt: build into a site dir outside the checkout,
# run the CUDA tests, then the profile and benchmarks named as arguments.
#
# Run from the repository root on the GPU machine:
#
#     bash benchmarks/gpu_session.sh build tests profile attention model sampling
#     QUICK=1 bash benchmarks/gpu_session.sh build tests-fps "profile:--optimizer --amp bf16"
#
# Stages (in the order given; a stage's failure is logged and later stages still run):
#   build        pip install grt (CUDA kernels, TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-9.0}) into $SITE,
#                and keep that site as $OUT/site-KEY.tar.gz (KEY: hash of torch, arch, csrc/ and the
#                build files).  Copied into .devcarry/ and carried, a later call on a fresh machine
#                reuses it instead of compiling (its Python files are refreshed from the checkout).
#                benchmarks/build_site_cpu.sh builds the same site on a machine without a GPU.
#   tests        pytest -x -k cuda over tests/          tests-all   the whole suite
#   tests-new    the CUDA cases of the ops whose kernels ran on a GPU only lately (layer_norm_gelu,
#                segment_softmax) and of the network (with its geometry side stream, grt.nn.streams,
#                not yet run on a GPU), predictor and trainer that call them, and the FPS-prefix
#                property (grt.packed.cloud_prefix_rows) on CUDA
#   tests-att    the CUDA cases of tests/test_attention.py but the 384 of every width and chunk: the
#                forward schedules against the reference, float64 references, edge cases (~430 tests)
#   tests-fps    the CUDA cases of tests/test_fps_small_cuda.py, test_fps.py and test_knn.py
#   ncu          Nsight Compute's throughput, occupancy and warp-stall sections of one launch of each
#                attention forward schedule, the Triton reference and a forward+backward
#                (benchmarks/ncu_attention.py; "ncu:--sizes 200000x64x16 --dtypes float32")
#   sanitize     compute-sanitizer memcheck over benchmarks/sanitize_ops.py, then racecheck --fast
#   torch-cluster  JIT-build torch_cluster's fps/knn (also done on first use by sampling/model; minutes
#                on a fresh machine, give it STAGE_TIMEOUT >= 300), kept as $OUT/tc-build-KEY.tar.gz;
#                copied into .devcarry/ and carried, a later call reuses it instead of compiling
#   profile      benchmarks/profile_model.py            attention  benchmarks/bench_attention.py
#   model        benchmarks/bench_model.py              sampling   benchmarks/bench_sampling.py
#   predictor    benchmarks/bench_predictor.py          train      benchmarks/bench_train.py
#   linear-grad  benchmarks/bench_linear_grad.py (the two weight-gradient forms of Linear(2 -> C))
#   grid         benchmarks/train_grid.py (Tables II/III): runs in /tmp/grt_grid_out, the report
#                (grid.json with every run, grid.md, grid.png) in $OUT/grid, rewritten after each
#                finished run -- a call may bring back at most 8 files, and a killed call keeps the
#                report.  Give it its own call: build (~70 s) + grid must fit the 600 s call limit,
#                e.g. STAGE_TIMEOUT=520 ... build "grid:--time-limit-s 480"; a later call on a fresh
#                machine goes on from a brought-back report with "grid:--resume-from PATH/grid.json".
# "stage:ARGS" passes extra arguments to a benchmark stage (one shell word, split on spaces).
#
# Environment: OUT (results folder, default ./gpu_out); SITE (default /tmp/grt_site, outside the
# checkout; a later call on the same warm machine may leave out "build");
# QUICK=1 (adds --quick to every benchmark); MPS=1 (the grid's runs share the GPU through MPS);
# STAGE_TIMEOUT (seconds per stage, default 420);
# GRT_TORCH_CLUSTER_SRC (an unpacked torch_cluster sdist; default: .devcarry/torch_cluster-*.tar.gz
# unpacked into /tmp/grt_tc, where its JIT build is kept too).  A .devcarry/tc-site-KEY.tar.gz of the
# same sdist, Python, torch and arch (benchmarks/build_site_cpu.sh with TORCH_CLUSTER=1) is put on
# PYTHONPATH instead: torch_cluster then imports, with no JIT build.
# Everything comes back in two files: $OUT/session.log (every stage's output and a summary at
# the end) and $OUT/results.json (each benchmark's JSON, keyed by stage).
set -uo pipefail
# The CUDA kernels of grt.ops.segment_softmax and grt.ops.layer_norm_gelu run by default (set
# GRT_SEGMENT_SOFTMAX_CUDA=0 / GRT_LAYER_NORM_GELU_CUDA=0 to send CUDA tensors to the twins;
# CUDA_KERNELS in src/grt/ops/segment.py and norm.py); bench_model.py --twin-ops
# segment_softmax,layer_norm_gelu times the twins beside them.  The H100 machine sets
# TORCH_CUDA_ARCH_LIST=9.0a: export TORCH_CUDA_ARCH_LIST=9.0 to reuse a site carried in .devcarry/.

REPO=$(pwd)
OUT=${OUT:-$REPO/gpu_out}
SITE=${SITE:-/tmp/grt_site}
STAGE_TIMEOUT=${STAGE_TIMEOUT:-420}
JSON_DIR=$(mktemp -d /tmp/grt_json.XXXXXX)
LOG=$OUT/session.log
mkdir -p "$OUT"
: > "$LOG"
SUMMARY=()

log() { echo "$@" | tee -a "$LOG"; }

# run_stage NAME CMD...: runs CMD with a timeout, its output appended to the log.
run_stage() {
    local name=$1; shift
    local t0=$SECONDS rc
    log ""
    log "=================== stage $name: $* ($(date -u +%H:%M:%S))"
    timeout --kill-after=10 "$STAGE_TIMEOUT" "$@" >> "$LOG" 2>&1
    rc=$?
    local status="ok"
    [ $rc -ne 0 ] && status="FAILED rc=$rc"
    [ $rc -eq 124 ] && status="TIMED OUT after ${STAGE_TIMEOUT}s"
    log "=================== stage $name: $status in $((SECONDS - t0)) s"
    SUMMARY+=("$(printf '%-16s %-28s %4d s' "$name" "$status" $((SECONDS - t0)))")
}

torch_cluster_src() {
    if [ -n "${GRT_TORCH_CLUSTER_SRC:-}" ]; then echo "$GRT_TORCH_CLUSTER_SRC"; return; fi
    local tarball
    tarball=$(ls "$REPO"/.devcarry/torch_cluster-*.tar.gz 2>/dev/null | head -n 1)
    [ -z "$tarball" ] && return
    local dest=/tmp/grt_tc
    [ -d "$dest" ] || { mkdir -p "$dest" && tar -xzf "$tarball" -C "$dest" 2>> "$LOG"; }
    local src
    src=$(ls -d "$dest"/torch_cluster-* 2>/dev/null | head -n 1)
    # a JIT build brought back by an earlier call: ninja finds it up to date and compiles nothing
    local built="$REPO/.devcarry/tc-build-$(tc_build_key).tar.gz"
    if [ -n "$src" ] && [ -f "$built" ] && [ ! -d "$src/build-cuda" ]; then
        mkdir -p "$src/build-cuda" && tar -xzf "$built" -C "$src/build-cuda" 2>> "$LOG" \
            && echo "torch_cluster: reusing the JIT build $built" >> "$LOG"
    fi
    echo "$src"
}

# The torch_cluster JIT build depends on torch, the card's arch and the source distribution.
tc_build_key() {
    { python3 -c "import torch; print(torch.__version__, torch.cuda.get_device_capability() if torch.cuda.is_available() else '')";
      ls "$REPO"/.devcarry/torch_cluster-*.tar.gz 2>/dev/null | head -n 1 | xargs -r basename; } | sha256sum | cut -c1-16
}

# After a stage that may have JIT-built torch_cluster: leave the build as $OUT/tc-build-KEY.tar.gz
# (copy it into .devcarry/ for the next call: the build takes minutes on a fresh machine).
keep_tc_build() {
    local src=${GRT_TORCH_CLUSTER_SRC:-} key
    [ -n "$src" ] && ls "$src"/build-cuda/*.so > /dev/null 2>&1 || return 0
    key=$(tc_build_key)
    [ -f "$REPO/.devcarry/tc-build-$key.tar.gz" ] || [ -f "$OUT/tc-build-$key.tar.gz" ] && return 0
    tar -czf "$OUT/tc-build-$key.tar.gz" -C "$src/build-cuda" . 2>> "$LOG"
    if [ "$(stat -c %s "$OUT/tc-build-$key.tar.gz" 2>/dev/null || echo 0)" -gt $((16 << 20)) ]; then
        log "torch_cluster: tc-build-$key.tar.gz is over 16 MiB and would not come back; not kept"
        rm -f "$OUT/tc-build-$key.tar.gz"
    else
        log "torch_cluster: JIT build kept as \$OUT/tc-build-$key.tar.gz"
    fi
}

# The compiled extension depends only on these inputs; hash them to name a reusable build.
kernel_key() {
    bash "$REPO/benchmarks/site_key.sh" python3 "${TORCH_CUDA_ARCH_LIST:-9.0}" "$REPO"
}

# build: reuse .devcarry/site-KEY.tar.gz when a call carries one of the same key (the compile of
# the same csrc/, setup and torch: ~70 s saved on a fresh machine), with the checkout's current
# Python files copied over it; else pip-install, and leave the site as $OUT/site-KEY.tar.gz
# (brought back if under the 16 MiB a returned file may have; copy it into .devcarry/ for the
# next call).  A reused site that fails to import grt's ops is rebuilt.
build_stage() {
    local key cached
    key=$(kernel_key)
    cached="$REPO/.devcarry/site-$key.tar.gz"
    if [ -f "$cached" ]; then
        rm -rf "$SITE" && mkdir -p "$SITE" && tar -xzf "$cached" -C "$SITE" \
            && (cd "$REPO/src" && find grt -name '*.py' ! -name _build_info.py) | while read -r f; do
                   mkdir -p "$SITE/$(dirname "$f")" && cp "$REPO/src/$f" "$SITE/$f"; done
        if python3 -c "import grt, torch; torch.ops.grt.fps.default; torch.ops.grt.knn.default" >> "$LOG" 2>&1
        then
            log "build: reused $cached (no compile)"
            SUMMARY+=("$(printf '%-16s %-28s %4d s' build "reused site-$key" 0)")
            return
        fi
        log "build: the reused site does not import; building"
    fi
    run_stage build env TORCH_CUDA_ARCH_LIST="${TORCH_CUDA_ARCH_LIST:-9.0}" MAX_JOBS="${MAX_JOBS:-16}" \
        python3 -m pip install --no-build-isolation --no-deps --upgrade --target "$SITE" "$REPO"
    # the extension's host debug sections are two thirds of its 53 MB; without them (device code and
    # its -lineinfo stay) the kept site is ~5 MB, which travels as a carry far more reliably
    command -v strip > /dev/null && find "$SITE/grt" -maxdepth 1 -name '_C*.so' -exec strip --strip-debug {} + 2>> "$LOG"
    tar -czf "$OUT/site-$key.tar.gz" -C "$SITE" --exclude=__pycache__ . 2>> "$LOG"
    if [ "$(stat -c %s "$OUT/site-$key.tar.gz" 2>/dev/null || echo 0)" -gt $((16 << 20)) ]; then
        log "build: site-$key.tar.gz is over 16 MiB and would not come back; not kept"
        rm -f "$OUT/site-$key.tar.gz"
    fi
}

# MPS=1: the grid's runs share the GPU through the CUDA Multi-Process Service, so the kernels of
# its parallel processes overlap instead of taking turns on the card (time-slicing).  If the
# daemon does not start or a CUDA client cannot use it, the grid runs without it (logged).
start_mps() {
    if ! command -v nvidia-cuda-mps-control > /dev/null; then
        log "mps: nvidia-cuda-mps-control not found; the runs time-slice the GPU"; return
    fi
    export CUDA_MPS_PIPE_DIRECTORY=/tmp/grt_mps/pipe CUDA_MPS_LOG_DIRECTORY=/tmp/grt_mps/log
    mkdir -p "$CUDA_MPS_PIPE_DIRECTORY" "$CUDA_MPS_LOG_DIRECTORY"
    if nvidia-cuda-mps-control -d >> "$LOG" 2>&1 && timeout 60 python3 -c \
        "import torch; assert torch.ones(8, device='cuda').sum().item() == 8" >> "$LOG" 2>&1; then
        log "mps: started (the runs' kernels share the GPU)"
    else
        log "mps: did not start; the runs time-slice the GPU"; stop_mps
    fi
}

stop_mps() {
    [ -n "${CUDA_MPS_PIPE_DIRECTORY:-}" ] || return 0
    echo quit | timeout 20 nvidia-cuda-mps-control >> "$LOG" 2>&1
    unset CUDA_MPS_PIPE_DIRECTORY CUDA_MPS_LOG_DIRECTORY
}

# bench NAME SCRIPT [ARGS...]: a benchmark script with --json into the bundle (and --quick with QUICK=1).
bench() {
    local name=$1 script=$2; shift 2
    local extra=()
    [ "${QUICK:-0}" = 1 ] && extra+=(--quick)
    run_stage "$name" python3 "$REPO/benchmarks/$script" "${extra[@]}" "$@" --json "$JSON_DIR/$name.json"
}

# torch_cluster installed from its sdist on a machine without a GPU (build_site_cpu.sh with
# TORCH_CLUSTER=1): unpacked and put on PYTHONPATH, so `import torch_cluster` needs no JIT build
tc_site() {
    local sdist key
    sdist=$(ls "$REPO"/.devcarry/torch_cluster-*.tar.gz 2>/dev/null | head -n 1)
    [ -n "$sdist" ] || return 0
    key=$(bash "$REPO/benchmarks/site_key.sh" python3 "${TORCH_CUDA_ARCH_LIST:-9.0}" --tc "$sdist")
    [ -f "$REPO/.devcarry/tc-site-$key.tar.gz" ] || return 0
    mkdir -p /tmp/grt_tc_site && tar -xzf "$REPO/.devcarry/tc-site-$key.tar.gz" -C /tmp/grt_tc_site 2>> "$LOG" \
        && echo /tmp/grt_tc_site
}

TC_SITE=$(tc_site)
export PYTHONPATH=$SITE${TC_SITE:+:$TC_SITE}
export PYTHONUNBUFFERED=1
export GRT_TORCH_CLUSTER_SRC
GRT_TORCH_CLUSTER_SRC=$(torch_cluster_src)

log "grt GPU session $(date -u)   repo $REPO   commit $(git -C "$REPO" rev-parse --short HEAD 2>/dev/null || echo '?')"
log "stages: $*"
nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv 2>&1 | tee -a "$LOG"
python3 -c "import torch, sys; print('python', sys.version.split()[0], 'torch', torch.__version__, 'cuda', torch.version.cuda)" 2>&1 | tee -a "$LOG"
log "torch_cluster source: ${GRT_TORCH_CLUSTER_SRC:-none}; installed site: ${TC_SITE:-none}"
[ -n "$TC_SITE" ] && python3 -c "import torch_cluster; print('torch_cluster', torch_cluster.__version__, 'imports')" >> "$LOG" 2>&1

for spec in "$@"; do
    stage=${spec%%:*}
    args=()
    [ "$spec" != "$stage" ] && read -r -a args <<< "${spec#*:}"
    case $stage in
        build) build_stage ;;
        tests) run_stage tests python3 -m pytest -q -x -k cuda "${args[@]}" "$REPO/tests" ;;
        tests-new) run_stage tests-new python3 -m pytest -q -k "cuda or fps_of_an_fps_sample" "${args[@]}" \
                       "$REPO/tests/test_norm.py" "$REPO/tests/test_segment.py" "$REPO/tests/test_properties_segment.py" \
                       "$REPO/tests/test_properties_sampling.py" "$REPO/tests/test_nn.py" \
                       "$REPO/tests/test_predictor.py" "$REPO/tests/test_train.py" "$REPO/tests/test_losses.py" ;;
        tests-att) run_stage tests-att python3 -m pytest -q -k "cuda and not every_width" "${args[@]}" \
                       "$REPO/tests/test_attention.py" ;;
        tests-all) run_stage tests-all python3 -m pytest -q -x "${args[@]}" "$REPO/tests" ;;
        tests-fps) run_stage tests-fps python3 -m pytest -q "${args[@]}" "$REPO/tests/test_fps_small_cuda.py" \
                       "$REPO/tests/test_fps.py" "$REPO/tests/test_knn.py" -k cuda ;;
        ncu) run_stage ncu ncu --clock-control none -k "regex:gva_|fwd" --section SpeedOfLight --section Occupancy \
                 --section WarpStateStats --section MemoryWorkloadAnalysis --section LaunchStats \
                 python3 "$REPO/benchmarks/ncu_attention.py" "${args[@]}" ;;
        sanitize) run_stage memcheck compute-sanitizer --tool memcheck --error-exitcode 3 \
                      python3 "$REPO/benchmarks/sanitize_ops.py" "${args[@]}"
                  run_stage racecheck compute-sanitizer --tool racecheck --error-exitcode 3 \
                      python3 "$REPO/benchmarks/sanitize_ops.py" --fast ;;
        torch-cluster) run_stage torch-cluster python3 "$REPO/benchmarks/bench_sampling.py" --build-torch-cluster-only
                       keep_tc_build ;;
        profile) bench profile profile_model.py "${args[@]}" ;;
        attention) bench attention bench_attention.py "${args[@]}" ;;
        model) bench model bench_model.py "${args[@]}"; keep_tc_build ;;
        sampling) bench sampling bench_sampling.py "${args[@]}"; keep_tc_build ;;
        predictor) bench predictor bench_predictor.py "${args[@]}" ;;
        train) bench train bench_train.py "${args[@]}" ;;
        linear-grad) bench linear-grad bench_linear_grad.py "${args[@]}" ;;
        grid) [ "${MPS:-0}" = 1 ] && start_mps
              run_stage grid python3 "$REPO/benchmarks/train_grid.py" --out /tmp/grt_grid_out \
                  --report "$OUT/grid" "${args[@]}"
              stop_mps ;;
        *) log "unknown stage '$stage' (skipped)"; SUMMARY+=("$(printf '%-16s %s' "$stage" 'UNKNOWN')") ;;
    esac
done

python3 - "$JSON_DIR" "$OUT/results.json" <<'EOF' 2>&1 | tee -a "$LOG"
import json, os, sys
src, dst = sys.argv[1:]
bundle = {}
for name in sorted(os.listdir(src)):
    try:
        with open(os.path.join(src, name)) as f:
            bundle[name[:-5]] = json.load(f)
    except (OSError, ValueError) as exc:  # keep the others
        bundle[name[:-5]] = {"error": f"{type(exc).__name__}: {exc}"}
with open(dst, "w") as f:
    json.dump(bundle, f, indent=1)
print(f"results.json: {', '.join(bundle) or 'no benchmark JSON'}")
EOF
rm -rf "$JSON_DIR"

log ""
log "=================== summary"
for line in "${SUMMARY[@]}"; do log "$line"; done
