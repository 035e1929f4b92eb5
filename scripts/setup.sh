#!/bin/bash
# One-time (idempotent) setup of a Debian 12 machine for insmos: apt packages for ROS 1 and the
# C++ core, and a Python venv with torch on the *system* Python (so rospy and torch import in one
# interpreter). The venv lives outside the clone and is reused while training/requirements.txt is
# unchanged. Prints one line a step (apt, venv, pip, package, check) with its elapsed time; the
# steps' own output goes to a log ($INSMOS_SETUP_LOG, default log/setup.log of the clone), whose
# tail is printed when a step fails. Prints the venv path as its last line ("INSMOS_VENV=...").
#
#   scripts/setup.sh            apt + venv + training package
#   scripts/setup.sh --no-apt   skip apt (e.g. not root; packages must already be there)
#   scripts/setup.sh --rviz     also install rviz (not needed for tests)
set -eo pipefail

# pyenv shadows Debian's python3 (which owns rospy, catkin_pkg, rosbag): never let it be picked.
export PATH=/usr/sbin:/usr/bin:/sbin:/bin
unset PYENV_VERSION PYTHONPATH

repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cache=${INSMOS_CACHE:-$HOME/.cache/insmos}
with_apt=1
with_rviz=0
for arg in "$@"; do
  case "$arg" in
    --no-apt) with_apt=0 ;;
    --rviz) with_rviz=1 ;;
    *) echo "setup.sh: unknown argument '$arg'" >&2; exit 2 ;;
  esac
done

apt_packages=(
  # ROS 1 as Debian packages (ros_comm 1.15, catkin, nodelet, tf2, message generation)
  ros-core-dev rosbash libnodelet-dev libnodeletlib-dev libnodeletlib-tools python3-nodelet
  pluginlib-dev libtf2-ros-dev libtf2-eigen-dev libtf2-sensor-msgs-dev python3-tf2-ros tf2-tools
  python3-sensor-msgs python3-geometry-msgs python3-visualization-msgs python3-diagnostic-msgs
  python3-rosgraph-msgs python3-tf2-msgs python3-rosbag
  libvisualization-msgs-dev libdiagnostic-updater-dev
  libdynamic-reconfigure-config-init-mutex-dev python3-dynamic-reconfigure
  # build tools; colcon needs its plugins spelled out with --no-install-recommends
  colcon python3-colcon-ros python3-colcon-cmake python3-colcon-bash python3-colcon-package-selection
  python3-colcon-package-information python3-colcon-parallel-executor python3-colcon-output
  python3-colcon-test-result cmake g++ make ccache
  # the C++ core
  libeigen3-dev nlohmann-json3-dev libgtest-dev
  # scripts/fuzz.sh: clang with libFuzzer and the sanitizer runtimes (-fsanitize=fuzzer,address,undefined)
  clang libclang-rt-14-dev
  # the optional PCL adapter (include/insmos/pcl/, target insmos_pcl; ~1 GB with its dependencies)
  libpcl-dev
  # the Python venv
  python3-venv python3-pip
)
[ "$with_rviz" = 1 ] && apt_packages+=(rviz)

# One line a step with its elapsed time; the steps' own output goes to the log.
log=${INSMOS_SETUP_LOG:-$repo/log/setup.log}
mkdir -p "$(dirname "$log")"
: > "$log"
echo "setup: full log in $log"
# step NAME COMMAND...: runs COMMAND with its output in the log; on failure, prints the log's tail.
step() {
  local name=$1 start=$SECONDS
  shift
  printf 'setup: %-8s ... ' "$name"
  echo "=== $name: $*" >> "$log"
  if "$@" >> "$log" 2>&1; then
    echo "done ($((SECONDS - start)) s)"
  else
    local rc=$?
    echo "FAILED ($((SECONDS - start)) s); the end of $log:"
    tail -n 30 "$log" >&2
    exit "$rc"
  fi
}

if [ "$with_apt" = 1 ]; then
  missing=()
  for p in "${apt_packages[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
  if [ ${#missing[@]} -gt 0 ]; then
    if [ "$(id -u)" != 0 ]; then
      echo "setup: apt packages are missing and this is not root; rerun as root or with --no-apt: ${missing[*]}" >&2
      exit 1
    fi
    export DEBIAN_FRONTEND=noninteractive
    apt_install() {
      apt-get update -q
      apt-get install -y -q --no-install-recommends "$@"
    }
    echo "setup: installing ${#missing[@]} apt packages (libpcl-dev alone is ~1 GB): ${missing[*]}"
    step apt apt_install "${missing[@]}"
  else
    echo "setup: apt      ... present"
  fi
fi

# The venv is keyed by the requirements and the interpreter, so an unchanged set is reused.
key=$( (cat "$repo/training/requirements.txt"; /usr/bin/python3 --version) | sha256sum | cut -c1-12)
venv="$cache/venv-$key"
if [ ! -f "$venv/.complete" ]; then
  make_venv() {
    rm -rf "$venv"
    mkdir -p "$cache"
    /usr/bin/python3 -m venv --system-site-packages "$venv"
    "$venv/bin/pip" install -q --upgrade "pip>=23" "setuptools>=68" wheel
  }
  step venv make_venv
  echo "setup: pip installs training/requirements.txt into $venv (torch is ~5 GB on a fresh machine)"
  step pip "$venv/bin/pip" install -q -r "$repo/training/requirements.txt"
  touch "$venv/.complete"
else
  echo "setup: venv     ... reusing $venv"
fi
# The training package points at this clone (editable), so it is (re)installed every time; fast.
# The venv is shared by every clone on the machine, so that link follows the last clone set up;
# train.py, pytest (pytest.ini: pythonpath) and scripts/*.py therefore put their own clone's
# training/ first on sys.path and never depend on it. setuptools' warnings go to the log.
step package "$venv/bin/pip" install -q --no-deps --no-build-isolation -e "$repo/training"
step check "$venv/bin/python" -c "import torch, rospy, insmos_train; print('setup: torch', torch.__version__, '+ rospy OK')"
echo "INSMOS_VENV=$venv"
