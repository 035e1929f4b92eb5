#!/bin/bash
# C++ core vs PyTorch reference, per stage, on the same model, scans and thread count, one after
# the other in one run (docs/BENCHMARKS.md):
#
#   scripts/benchmark.sh [--model M.json] [--threads N] [--sim-scans K] [--real-scans K]
#                        [--no-sim] [--no-real] [--no-refine] [--baseline BIN] [--out DIR] [--docs]
#
#   --model M.json    exported model (default: an untrained `lite`, train.py init --config lite)
#   --threads N       threads of both sides (default 1): insmos_offline --threads N, train.py
#                     predict --threads N (torch), OMP_NUM_THREADS=N (the native sparse kernels)
#   --sim-scans K     simulated hdl64 scans (default 30; train.py simulate --sensor hdl64 --seed 7)
#   --real-scans K    scans of the real SemanticKITTI sample (default 40: all of them), when present
#   --baseline BIN    also the previous release's insmos_offline on the same scans, right after
#                     this one (build it from its tag: git worktree add /tmp/prev TAG &&
#                     /tmp/prev/scripts/build.sh --core-only; BIN=/tmp/prev/build-core/insmos_offline)
#   --out DIR         work folder (default /tmp/insmos_bench); data and models in it are reused
#   --docs            (re)write this run's sections of docs/BENCHMARKS.md (one per data set, thread
#                     count and refinement setting)
#
# Env: INSMOS_VENV (the Python venv; default: scripts/setup.sh --no-apt), INSMOS_OFFLINE (the
# binary; default: the newest of build-core/, build/insmos/devel/lib/insmos/, install/; built with
# scripts/build.sh --core-only when there is none), INSMOS_SHARED_DATA (default ../shared/data).
set -eo pipefail
export PATH=/usr/sbin:/usr/bin:/sbin:/bin
unset PYENV_VERSION PYTHONPATH
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"

model="" threads=1 sim_scans=30 real_scans=40 do_sim=1 do_real=1 refine=1 out=/tmp/insmos_bench docs=0 baseline=""
argv=("$@")
while [ $# -gt 0 ]; do
  case "$1" in
    --model) model=$(realpath "$2"); shift ;;
    --threads) threads=$2; shift ;;
    --sim-scans) sim_scans=$2; shift ;;
    --real-scans) real_scans=$2; shift ;;
    --no-sim) do_sim=0 ;;
    --no-real) do_real=0 ;;
    --no-refine) refine=0 ;;
    --baseline) baseline=$(realpath "$2"); shift ;;
    --out) out=$2; shift ;;
    --docs) docs=1 ;;
    -h | --help) sed -n '2,20p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "benchmark.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
  esac
  shift
done
mkdir -p "$out"
out=$(realpath "$out")

# ---- the two implementations
if [ -z "$INSMOS_VENV" ]; then
  INSMOS_VENV=$(scripts/setup.sh --no-apt | tail -n 1)
  INSMOS_VENV=${INSMOS_VENV#INSMOS_VENV=}
fi
py="$INSMOS_VENV/bin/python"
[ -x "$py" ] || { echo "benchmark.sh: no Python at $py (run scripts/setup.sh)" >&2; exit 2; }

offline=${INSMOS_OFFLINE:-}
if [ -z "$offline" ]; then
  offline=$(ls -t build-core/insmos_offline build/insmos/devel/lib/insmos/insmos_offline \
    install/insmos/lib/insmos/insmos_offline 2>/dev/null | head -n 1 || true)
fi
if [ -z "$offline" ]; then
  echo "benchmark.sh: no insmos_offline built; building the core (scripts/build.sh --core-only)" >&2
  scripts/build.sh --core-only >&2
  offline=build-core/insmos_offline
fi
offline=$(realpath "$offline")
echo "C++:     $offline"
echo "PyTorch: $py training/train.py predict"

# ---- model and data
if [ -z "$model" ]; then
  model="$out/models/lite.json"
  [ -f "$model" ] || "$py" training/train.py init --config lite --seed 0 --out "$model"
fi
[ -f "$model" ] || { echo "benchmark.sh: no model $model" >&2; exit 2; }

datasets=()
if [ "$do_sim" = 1 ]; then
  sim_root="$out/sim_hdl64_seed7_$sim_scans"
  if [ ! -f "$sim_root/.complete" ]; then
    "$py" training/train.py simulate --out "$sim_root" --scans "$sim_scans" --sensor hdl64 --seed 7 --quiet
    touch "$sim_root/.complete"
  fi
  datasets+=("sim_hdl64|simulated hdl64 (train.py simulate --sensor hdl64 --seed 7)|$sim_root/sequences/00|$((sim_scans - 1))")
fi
shared=${INSMOS_SHARED_DATA:-$repo/../shared/data}
real_seq="$shared/semantickitti_seq00_0-39/sequences/00"
if [ "$do_real" = 1 ]; then
  if [ -d "$real_seq/velodyne" ]; then
    datasets+=("kitti00|real SemanticKITTI sequence 00, scans 0-$((real_scans - 1))|$(realpath "$real_seq")|$((real_scans - 1))")
  else
    echo "benchmark.sh: no real scans at $real_seq: skipped" >&2
  fi
fi
[ ${#datasets[@]} -gt 0 ] || { echo "benchmark.sh: nothing to run" >&2; exit 2; }

refine_flag=()
[ "$refine" = 1 ] || refine_flag=(--no-refine)
cpu=$(lscpu 2>/dev/null | sed -n 's/^Model name: *//p' | head -n 1)
commit=$(git rev-parse --short HEAD 2>/dev/null || echo "?")

for entry in "${datasets[@]}"; do
  IFS='|' read -r key title seq last <<<"$entry"
  key="${key}_t${threads}"
  [ "$refine" = 1 ] || key="${key}_norefine"
  run="$out/runs/$key"
  rm -rf "$run"
  mkdir -p "$run"
  load_before=$(cut -d' ' -f1-3 /proc/loadavg)
  echo
  echo "=== $title: C++ core ($threads thread(s))"
  "$offline" --model "$model" --sequence "$seq" --out "$run/cpp" --threads "$threads" --last "$last" \
    "${refine_flag[@]}" --progress-every 10
  baseline_args=()
  if [ -n "$baseline" ]; then
    echo "=== $title: previous C++ core $baseline ($threads thread(s))"
    "$baseline" --model "$model" --sequence "$seq" --out "$run/prev" --threads "$threads" --last "$last" \
      "${refine_flag[@]}" --progress-every 10
    baseline_args=(--baseline "$run/prev/timing.json")
  fi
  echo "=== $title: PyTorch reference ($threads thread(s))"
  OMP_NUM_THREADS=$threads MKL_NUM_THREADS=$threads "$py" training/train.py predict --model "$model" \
    --sequence "$seq" --out "$run/py" --threads "$threads" --last "$last" "${refine_flag[@]}" --quiet
  load_after=$(cut -d' ' -f1-3 /proc/loadavg)
  echo
  docs_args=()
  if [ "$docs" = 1 ]; then
    docs_args=(--docs docs/BENCHMARKS.md --key "$key"
      --command "scripts/benchmark.sh ${argv[*]}"
      --machine "Machine: $cpu, $(nproc) cores (shared: load average $load_before before, $load_after after); $(date -u +%Y-%m-%d), commit $commit; C++ $(basename "$offline") from $(dirname "${offline#"$repo"/}")${baseline:+, previous C++ $baseline}, PyTorch $("$py" -c 'import torch; print(torch.__version__)').")
  fi
  "$py" scripts/bench_compare.py --cpp "$run/cpp/timing.json" --python "$run/py/timing.json" --title "$title" \
    "${baseline_args[@]}" "${docs_args[@]}"
done
