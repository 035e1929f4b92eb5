#!/bin/bash
# Builds and runs one libFuzzer target (test/fuzz/, docs/ROS.md "Failure behaviour"):
#
#   scripts/fuzz.sh TARGET SECONDS     TARGET: cloud_conversion | model_loader | params
#   scripts/fuzz.sh all SECONDS        each target in turn, SECONDS each (what CI runs, 60 s)
#   scripts/fuzz.sh TARGET --build     build only
#
# clang with -fsanitize=fuzzer,address,undefined, into build-fuzz/ (scripts/setup.sh installs
# clang and libclang-rt-14-dev). The seed corpus test/fuzz/corpus/TARGET is read only; new inputs go
# to build-fuzz/corpus/TARGET, a finding to build-fuzz/artifacts/ (reproduce it with
# `build-fuzz/fuzz_TARGET FILE`). Exit status non-zero on a finding. The last line says how many
# inputs ran: "fuzz TARGET: N executions in S s, clean".
# Env: INSMOS_JOBS (compile jobs, default all cores), INSMOS_FUZZ_ARGS (more libFuzzer options).
set -eo pipefail
export PATH=/usr/sbin:/usr/bin:/sbin:/bin
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"

targets=(cloud_conversion model_loader params)
target=${1:?usage: scripts/fuzz.sh TARGET|all SECONDS|--build}
arg=${2:?usage: scripts/fuzz.sh TARGET|all SECONDS|--build}
if [ "$target" = all ]; then
  for t in "${targets[@]}"; do "$0" "$t" "$arg"; done
  exit 0
fi
case " ${targets[*]} " in
  *" $target "*) ;;
  *) echo "fuzz.sh: unknown target '$target' (one of: ${targets[*]}, all)" >&2; exit 2 ;;
esac
command -v clang++ > /dev/null || { echo "fuzz.sh: clang++ is missing (scripts/setup.sh installs it)" >&2; exit 1; }

build=$repo/build-fuzz
mkdir -p "$build"
touch "$build/COLCON_IGNORE"
. "$repo/scripts/ccache.sh"
cmake -S test/fuzz -B "$build" -DCMAKE_CXX_COMPILER=clang++ -DCMAKE_BUILD_TYPE=None "${compiler_launcher[@]}" \
  > "$build/configure.log" ||
  { cat "$build/configure.log"; exit 1; }
cmake --build "$build" --target "fuzz_$target" --parallel "${INSMOS_JOBS:-$(nproc)}" > "$build/build_$target.log" 2>&1 ||
  { tail -n 40 "$build/build_$target.log"; exit 1; }
[ "$arg" = --build ] && exit 0

corpus=$build/corpus/$target
mkdir -p "$corpus" "$build/artifacts"
log=$build/fuzz_$target.log
# The model loader writes its two files for every input: keep them in memory.
[ -d /dev/shm ] && export TMPDIR=${TMPDIR:-/dev/shm}
echo "fuzz $target: $arg s (log $log)"
set +e
# -rss_limit_mb / -malloc_limit_mb: a model or cloud that makes the code allocate GBs is a finding.
"$build/fuzz_$target" "$corpus" "test/fuzz/corpus/$target" -max_total_time="$arg" -print_final_stats=1 \
  -rss_limit_mb=2048 -malloc_limit_mb=1024 -timeout=20 -artifact_prefix="$build/artifacts/$target-" \
  ${INSMOS_FUZZ_ARGS:-} > "$log" 2>&1
rc=$?
set -e
execs=$(sed -n 's/^stat::number_of_executed_units: *//p' "$log" | tail -n 1)
seconds=$(sed -n 's/^stat::average_exec_per_sec: *//p' "$log" | tail -n 1)
if [ "$rc" != 0 ]; then
  tail -n 60 "$log"
  echo "fuzz $target: FINDING after ${execs:-?} executions (exit $rc); input in $build/artifacts/" >&2
  exit 1
fi
echo "fuzz $target: ${execs:-?} executions in $arg s (${seconds:-?}/s), clean"
