#!/bin/bash
# The main job (README): on a fresh Debian 12 machine or a prepared one,
#   1. set up (apt + venv, scripts/setup.sh; --no-setup skips apt) and build (scripts/build.sh),
#   2. simulate a 64-beam urban sequence (train.py simulate; kept in the demo folder),
#   3. turn it into a rosbag (kitti_to_bag: PointCloud2 + /tf + /clock),
#   4. play it through the nodelet with the shipped model models/default.json (launch/demo.launch),
#   5. print what it found: scans in/out, moving share (warm-up and full-window scans apart), boxes a
#      scan by class, latency, drops (the summary of `train.py report --real`), the moving IoU
#      against the ground truth.
# Options: --no-setup, --scans N (default 40), --rate R (bag playback rate, default 0.1: the core
# needs about 1 s a scan on 2 cores), --model M.json, --out DIR (default ~/.cache/insmos/demo).
# --bag BAG plays a bag of your own instead of steps 2-3 (PointCloud2 on --topic, default /points,
# and tf odom -> its frame); --sequence SEQDIR names the sequence it was made from (kitti_to_bag),
# whose labels/ and silver_labels/ it is then scored against.
set -eo pipefail
export PATH=/usr/sbin:/usr/bin:/sbin:/bin
unset PYENV_VERSION PYTHONPATH
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"

setup_args=()
scans=40
rate=0.1
model="$repo/models/default.json"
bag=
sequence=
topic=/points
out=${INSMOS_DEMO_DIR:-$HOME/.cache/insmos/demo}
while [ $# -gt 0 ]; do
  case "$1" in
    --no-setup) setup_args=(--no-apt) ;;
    --scans) scans=$2; shift ;;
    --rate) rate=$2; shift ;;
    --model) model=$(realpath "$2"); shift ;;
    --out) out=$2; shift ;;
    --bag) bag=$(realpath "$2"); shift ;;
    --sequence) sequence=$(realpath "$2"); shift ;;
    --topic) topic=$2; shift ;;
    *) echo "demo.sh: unknown argument '$1'" >&2; exit 2 ;;
  esac
  shift
done

echo "=== setup and build"
venv_line=$(scripts/setup.sh "${setup_args[@]}" | tail -n 1)
PY=${venv_line#INSMOS_VENV=}/bin/python
mkdir -p "$repo/log"
scripts/build.sh > "$repo/log/demo_build.log" 2>&1 || { tail -n 40 "$repo/log/demo_build.log"; exit 1; }
# the install space's setup.sh breaks under `set -u`; it is sourced without it
. install/setup.sh

mkdir -p "$out"
if [ -n "$bag" ]; then
  echo "=== running insmos on $bag ($model)"
  rm -rf "$out/run"
  exec "$PY" scripts/demo_run.py --bag "$bag" ${sequence:+--sequence "$sequence"} --topic "$topic" --model "$model" \
    --out "$out/run" --rate "$rate"
fi
seq_dir="$out/sim/sequences/00"
if [ ! -f "$seq_dir/.demo_$scans" ]; then
  echo "=== simulating $scans hdl64 scans (urban, seed 7)"
  rm -rf "$out/sim"
  "$PY" training/train.py simulate --out "$out/sim" --sequence 00 --scans "$scans" --seed 7 --sensor hdl64 \
    --scenario urban --quiet
  touch "$seq_dir/.demo_$scans"
fi
echo "=== writing the bag"
/usr/bin/python3 scripts/kitti_to_bag "$seq_dir" "$out/demo.bag" > "$out/kitti_to_bag.log"
echo "=== running insmos on it ($model)"
rm -rf "$out/run"
"$PY" scripts/demo_run.py --bag "$out/demo.bag" --sequence "$seq_dir" --model "$model" --out "$out/run" --rate "$rate"
