#!/bin/bash
# Every test of the project, on a fresh Debian 12 machine or a prepared one:
#   1. scripts/setup.sh   apt packages + the Python venv (reused when unchanged)
#   2. scripts/build.sh   colcon build of the catkin package (C++ core, nodelet, tools)
#   3. gtest              colcon test, gated on colcon test-result (colcon test alone exits 0)
#   4. pytest             training/tests (Python reference, simulator, readers) and test/ (C++ ⇄ Python
#                         parity, end-to-end runs with a real roscore)
# Options: --no-setup (skip step 1), --quick (pytest -m "not slow").
#   --sanitize   instead of 2-4: build with ASan + UBSan (scripts/build.sh --sanitize: build-asan/,
#                install-asan/; any finding aborts), run the gtests, the Segmenter gtests with
#                models (test/e2e_core/test_core_gtests.py) and the end-to-end ROS tests (test/e2e)
#                on that build. The Python-only and parity tests are left to the normal run.
set -eo pipefail
export PATH=/usr/sbin:/usr/bin:/sbin:/bin
unset PYENV_VERSION PYTHONPATH
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"

setup=1
sanitize=0
pytest_args=()
for arg in "$@"; do
  case "$arg" in
    --no-setup) setup=0 ;;
    --quick) pytest_args+=(-m "not slow") ;;
    --sanitize) sanitize=1 ;;
    *) echo "test.sh: unknown argument '$arg'" >&2; exit 2 ;;
  esac
done

started=$(date +%s)
stage() { echo; echo "=== $* ($(( $(date +%s) - started )) s)"; }

stage "setup"
if [ "$setup" = 1 ]; then
  venv_line=$(scripts/setup.sh | tee /dev/stderr | tail -n 1)
else
  venv_line=$(scripts/setup.sh --no-apt | tail -n 1)
fi
export INSMOS_VENV=${venv_line#INSMOS_VENV=}

if [ "$sanitize" = 1 ]; then
  stage "build (ASan + UBSan)"
  scripts/build.sh --sanitize
  export ASAN_OPTIONS=abort_on_error=1 UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1
  stage "gtest (ASan + UBSan, leaks checked)"
  . install-asan/setup.sh
  colcon --log-base log test --base-paths . --build-base build-asan --install-base install-asan \
    --event-handlers console_direct+ --return-code-on-test-failure
  colcon test-result --test-result-base build-asan --verbose
  stage "pytest (ASan + UBSan): test/e2e, test/e2e_core/test_core_gtests.py"
  set +e
  # ROS's own libraries leak at exit (singletons): leaks are not checked in the ROS processes.
  ASAN_OPTIONS=detect_leaks=0:abort_on_error=1 INSMOS_INSTALL=$repo/install-asan \
    INSMOS_CORE_BIN_DIR=$repo/build-asan/insmos/devel/lib/insmos INSMOS_E2E_LD_PRELOAD=$(gcc -print-file-name=libasan.so) \
    "$INSMOS_VENV/bin/python" -m pytest test/e2e test/e2e_core/test_core_gtests.py -q -rs
  rc=$?
  set -e
  stage "done, sanitized (pytest exit $rc)"
  exit "$rc"
fi

stage "build"
# The compiler's output goes to a log; its tail is printed when the build fails.
mkdir -p log
if scripts/build.sh > log/test_build.log 2>&1; then
  echo "build: done, full log in log/test_build.log"
else
  tail -n 60 log/test_build.log
  echo "build: FAILED, full log in log/test_build.log" >&2
  exit 1
fi

stage "gtest"
# setup.sh of the install space breaks under `set -u`; it is sourced here without it.
. install/setup.sh
colcon --log-base log test --base-paths . --build-base build --install-base install \
  --event-handlers console_direct+ --return-code-on-test-failure
colcon test-result --test-result-base build --verbose

stage "pytest"
set +e
"$INSMOS_VENV/bin/python" -m pytest training/tests test -q -rs "${pytest_args[@]}"
rc=$?
set -e
# 5 = "no tests collected": not a failure of the code under test, but say so.
if [ "$rc" = 5 ]; then
  echo "pytest collected no tests"
  rc=0
fi
stage "done (pytest exit $rc)"
exit "$rc"
