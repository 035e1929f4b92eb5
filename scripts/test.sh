#!/bin/bash
# Every test of the project, on a fresh Debian 12 machine or a prepared one:
#   1. scripts/setup.sh   apt packages + the Python venv (reused when unchanged)
#   2. scripts/build.sh   colcon build of the catkin package (C++ core, nodelet, tools)
#   3. gtest              colcon test, gated on colcon test-result (colcon test alone exits 0)
#   4. pytest             training/tests (Python reference, simulator, readers) and test/ (C++ ⇄ Python
#                         parity, end-to-end runs with a real roscore)
# Options: --no-setup (skip step 1), --quick (pytest -m "not slow").
set -eo pipefail
export PATH=/usr/sbin:/usr/bin:/sbin:/bin
unset PYENV_VERSION PYTHONPATH
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"

setup=1
pytest_args=()
for arg in "$@"; do
  case "$arg" in
    --no-setup) setup=0 ;;
    --quick) pytest_args+=(-m "not slow") ;;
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
