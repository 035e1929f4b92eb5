#!/bin/bash
# Soak test (docs/BENCHMARKS.md): a looped bag through the nodelet (in a manager) at the sensor
# rate for many scans; prints scans sent / received / answered / dropped by reason, the manager's
# RSS at start, after the warm-up and at the end, and latency percentiles. Fails when a scan is
# unaccounted for or the RSS grew by 5 % or more after the warm-up.
#
#   scripts/soak.sh [--scans N] [--rate HZ] [--model M.json] [--sensor vlp16|hdl64] [--real]
#                   [--params FILE] [--out DIR]
#
#   --scans N     scans to send (default 10000; 10000 at 10 Hz take about 17 minutes)
#   --rate HZ     sensor rate (default 10)
#   --model       default: the shipped models/default.json (lite, about 0.5 s a 64-beam scan on 2
#                 cores: most scans are then `overloaded` drops, which are counted, by design)
#   --sensor      simulated sequence's sensor (default vlp16: 16 beams, about 30k points a scan)
#   --real        the 40 real KITTI scans of ../shared/data instead of a simulated sequence
# Needs a build (scripts/build.sh) and the venv (scripts/setup.sh) for the simulator.
set -eo pipefail
export PATH=/usr/sbin:/usr/bin:/sbin:/bin
unset PYENV_VERSION PYTHONPATH
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"

scans=10000
rate=10
model=$repo/models/default.json
sensor=vlp16
real=0
params=
out=${INSMOS_SOAK_DIR:-$HOME/.cache/insmos/soak}
while [ $# -gt 0 ]; do
  case "$1" in
    --scans) scans=$2; shift ;;
    --rate) rate=$2; shift ;;
    --model) model=$(realpath "$2"); shift ;;
    --sensor) sensor=$2; shift ;;
    --real) real=1 ;;
    --params) params=$(realpath "$2"); shift ;;
    --out) out=$2; shift ;;
    *) echo "soak.sh: unknown argument '$1'" >&2; exit 2 ;;
  esac
  shift
done

[ -f install/setup.sh ] || { echo "soak.sh: no install space: run scripts/build.sh first" >&2; exit 1; }
. install/setup.sh
mkdir -p "$out"
if [ "$real" = 1 ]; then
  seq_dir=$repo/../shared/data/semantickitti_seq00_0-39/sequences/00
  [ -d "$seq_dir" ] || { echo "soak.sh: no real scans at $seq_dir" >&2; exit 1; }
  bag=$out/real.bag
else
  seq_dir=$out/sim_$sensor/sequences/00
  bag=$out/sim_$sensor.bag
  if [ ! -f "$seq_dir/.complete" ]; then
    venv_line=$(scripts/setup.sh --no-apt | tail -n 1)
    echo "soak: simulating 20 $sensor scans (seed 3)"
    rm -rf "$out/sim_$sensor"
    "${venv_line#INSMOS_VENV=}/bin/python" training/train.py simulate --out "$out/sim_$sensor" --scans 20 \
      --sensor "$sensor" --seed 3 --quiet
    touch "$seq_dir/.complete"
  fi
fi
[ -f "$bag" ] || /usr/bin/python3 scripts/kitti_to_bag "$seq_dir" "$bag" > "$out/kitti_to_bag.log"
run_args=(--bag "$bag" --model "$model" --out "$out/run" --scans "$scans" --rate "$rate")
[ -n "$params" ] && run_args+=(--params "$params")
exec /usr/bin/python3 scripts/soak_run.py "${run_args[@]}"
