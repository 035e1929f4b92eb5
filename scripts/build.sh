#!/bin/bash
# Build the insmos package (docs/BUILDING.md).
#
#   scripts/build.sh                  colcon build of the catkin package at the repository root
#                                     into build/ install/ log/; last line: INSMOS_SETUP=<setup.sh>
#   scripts/build.sh --core-only      plain CMake build of the ROS-free core, the tools and
#                                     insmos_core_tests into build-core/; last line:
#                                     INSMOS_BUILD_CORE=<folder> (then: ctest --test-dir <folder>)
#
# Options (both modes):
#   --debug | --relwithdebinfo        build type (default Release; env INSMOS_BUILD_TYPE)
#   --native                          -DINSMOS_NATIVE=ON (-march=native; not portable)
#   --sanitize                        colcon mode only: AddressSanitizer + UndefinedBehaviorSanitizer
#                                     (any finding aborts), RelWithDebInfo, into build-asan/
#                                     install-asan/ (scripts/test.sh --sanitize runs the tests on it)
#   -DNAME=VALUE                      passed to CMake as is (e.g. -DINSMOS_OPENMP=ON)
# Env: INSMOS_JOBS (parallel compile jobs, default: all cores).
#
# Idempotent: a second run with nothing changed only re-checks (a few seconds). Changing the
# build type or a -D option reconfigures.
set -eo pipefail

# pyenv shadows Debian's python3, which owns catkin_pkg, genmsg, rospy: never let it be picked.
export PATH=/usr/sbin:/usr/bin:/sbin:/bin
unset PYENV_VERSION

repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"

. "$repo/scripts/ccache.sh"
mode=colcon
sanitize=0
build_type=${INSMOS_BUILD_TYPE:-Release}
jobs=${INSMOS_JOBS:-$(nproc)}
cmake_args=("${compiler_launcher[@]}")
for arg in "$@"; do
  case "$arg" in
    --core-only) mode=core ;;
    --debug) build_type=Debug ;;
    --relwithdebinfo) build_type=RelWithDebInfo ;;
    --native) cmake_args+=(-DINSMOS_NATIVE=ON) ;;
    --sanitize) sanitize=1 ;;
    -D*) cmake_args+=("$arg") ;;
    -h | --help) sed -n '2,20p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "build.sh: unknown argument '$arg' (see --help)" >&2; exit 2 ;;
  esac
done

if [ "$mode" = core ]; then
  build_dir="$repo/build-core"
  mkdir -p "$build_dir"
  # Keep colcon (run from the root or a workspace above) out of this folder.
  touch "$build_dir/COLCON_IGNORE"
  cmake -S "$repo" -B "$build_dir" -DINSMOS_CORE_ONLY=ON -DCMAKE_BUILD_TYPE="$build_type" \
    "${cmake_args[@]}"
  cmake --build "$build_dir" --parallel "$jobs"
  echo "INSMOS_BUILD_CORE=$build_dir"
  exit 0
fi

bases=(--build-base build --install-base install)
if [ "$sanitize" = 1 ]; then
  bases=(--build-base build-asan --install-base install-asan)
  build_type=RelWithDebInfo
  flags="-fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer"
  cmake_args+=("-DCMAKE_CXX_FLAGS=$flags" "-DCMAKE_EXE_LINKER_FLAGS=-fsanitize=address,undefined"
               "-DCMAKE_SHARED_LINKER_FLAGS=-fsanitize=address,undefined")
fi

# colcon finds the one package at the repository root and does not descend below it (so
# training/, build-core/ and its own build/ install/ log/ are never taken for packages).
# console_cohesion+ prints each package's whole output when it finishes, errors included.
MAKEFLAGS="-j$jobs" colcon --log-base log build \
  --base-paths . \
  "${bases[@]}" \
  --event-handlers console_cohesion+ \
  --cmake-args -DCMAKE_BUILD_TYPE="$build_type" -DPYTHON_EXECUTABLE=/usr/bin/python3 \
  "${cmake_args[@]}"

echo "INSMOS_SETUP=$repo/${bases[3]}/setup.sh"
