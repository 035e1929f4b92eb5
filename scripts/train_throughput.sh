#!/bin/bash
# Training throughput of `lite` and `paper`, one after the other in one run, on the same data and
# threads (docs/TRAINING.md): prints each run's log row (train_scans_per_s) and the load average.
#
#   scripts/train_throughput.sh SEQDIR [STEPS] [THREADS]      (defaults: 6 steps, 2 threads)
set -eo pipefail
export PATH=/usr/sbin:/usr/bin:/sbin:/bin
unset PYENV_VERSION PYTHONPATH
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
seq=${1:?usage: scripts/train_throughput.sh SEQDIR [STEPS] [THREADS]}
steps=${2:-6} threads=${3:-2}
if [ -z "$INSMOS_VENV" ]; then
  INSMOS_VENV=$(scripts/setup.sh --no-apt | tail -n 1)
  INSMOS_VENV=${INSMOS_VENV#INSMOS_VENV=}
fi
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
for config in lite paper; do
  echo "== $config, load $(cut -d' ' -f1-3 /proc/loadavg)"
  OMP_WAIT_POLICY=PASSIVE "$INSMOS_VENV/bin/python" training/train.py fit --config "$config" --train "$seq" \
    --out "$work/$config" --max-steps "$steps" --threads "$threads" --quiet \
    --set train.epochs=1 "train.epoch_windows=$((2 * steps))" | grep -E "epoch=|parameters"
done
echo "== done, load $(cut -d' ' -f1-3 /proc/loadavg)"
