#!/bin/bash
# Training throughput (docs/TRAINING.md, "Throughput"): `fit` for a few steps per config on the
# same data and threads, printing each run's log row (train_scans_per_s: windows a second, wall
# clock, data loading included) and the load average.
#
#   scripts/train_throughput.sh SEQDIR [STEPS] [THREADS] [--configs lite,paper] [--against REV] [--rounds N]
#                               [--processes 1,2]
#
# Defaults: 6 steps, 2 threads, configs lite and paper, 1 round, 1 process. --against REV also runs
# the training code of git revision REV (a temporary worktree), this tree and REV alternating config
# by config and round by round so that a drifting load hits both alike, e.g. `--against 063bdff`
# for the release the issue measured. --processes P1,P2,...: each P also runs as P data-parallel
# processes (torchrun, gloo) sharing the THREADS, each with THREADS / P threads and a batch of
# 2 / P windows, so that every run takes the same global batch of 2 and the same steps.
set -eo pipefail
export PATH=/usr/sbin:/usr/bin:/sbin:/bin
unset PYENV_VERSION PYTHONPATH
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
usage="usage: scripts/train_throughput.sh SEQDIR [STEPS] [THREADS] [--configs C1,C2] [--against REV] [--rounds N] [--processes P1,P2]"
positional=() configs=lite,paper against="" rounds=1 processes=1
while [ $# -gt 0 ]; do
  case "$1" in
    --configs) configs=${2:?$usage}; shift 2 ;;
    --against) against=${2:?$usage}; shift 2 ;;
    --rounds) rounds=${2:?$usage}; shift 2 ;;
    --processes) processes=${2:?$usage}; shift 2 ;;
    -*) echo "$usage" >&2; exit 2 ;;
    *) positional+=("$1"); shift ;;
  esac
done
seqdir=${positional[0]:?$usage}
steps=${positional[1]:-6} threads=${positional[2]:-2}
[ -d "$seqdir" ] || { echo "train_throughput.sh: no sequence folder $seqdir" >&2; exit 2; }
seqdir=$(cd "$seqdir" && pwd)
if [ -z "$INSMOS_VENV" ]; then
  INSMOS_VENV=$(scripts/setup.sh --no-apt | tail -n 1)
  INSMOS_VENV=${INSMOS_VENV#INSMOS_VENV=}
fi
work=$(mktemp -d)
trees=("$repo")
if [ -n "$against" ]; then
  git -C "$repo" worktree add --quiet --detach "$work/against" "$against"
  trees=("$work/against" "$repo")
fi
cleanup() {
  [ -n "$against" ] && git -C "$repo" worktree remove --force "$work/against" 2> /dev/null
  rm -rf "$work"
}
trap cleanup EXIT
for p in ${processes//,/ }; do
  if ! [[ $p =~ ^[12]$ ]]; then echo "train_throughput.sh: --processes takes 1 or 2 (a global batch of 2 windows), not $p" >&2; exit 2; fi
done
echo "command: scripts/train_throughput.sh $seqdir $steps $threads --configs $configs${against:+ --against $against} --rounds $rounds --processes $processes"
for round in $(seq 1 "$rounds"); do
  for config in ${configs//,/ }; do
    for p in ${processes//,/ }; do
      for tree in "${trees[@]}"; do
        name=this; [ "$tree" = "$repo" ] || name=$against
        per=$((threads / p)); [ "$per" -ge 1 ] || per=1
        launch=("$INSMOS_VENV/bin/python")
        [ "$p" = 1 ] || launch=("$INSMOS_VENV/bin/torchrun" --standalone --nproc_per_node "$p")
        echo "== $config, $name, $p process(es) x $per thread(s), round $round, load $(cut -d' ' -f1-3 /proc/loadavg)"
        (cd "$tree" && OMP_WAIT_POLICY=PASSIVE "${launch[@]}" training/train.py fit --config "$config" \
          --train "$seqdir" --out "$work/run-$config-$name-$p-$round" --max-steps "$steps" --threads "$per" --quiet \
          --set train.epochs=1 "train.epoch_windows=$((2 * steps))" "train.batch_size=$((2 / p))" 2>&1 |
          grep -E "epoch=|parameters")
      done
    done
  done
done
echo "== done, load $(cut -d' ' -f1-3 /proc/loadavg)"
