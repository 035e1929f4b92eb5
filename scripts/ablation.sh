#!/bin/bash
# The ablation runs of docs/RESULTS.md (the shape of the paper's Table IV): every variant in
# training/configs/ablation_*.json trained with the same budget, one after the other:
#
#   scripts/ablation.sh --data ROOT --out DIR [--init CKPT] [--steps S] [--threads T]
#
#   --data ROOT    made by `train.py dataset --recipe default` (ROOT/train, ROOT/val)
#   --out DIR      one fit run per variant: DIR/ablation_<variant>/{best.pt,log.csv}; a variant
#                  whose best.pt exists is kept (rerun: delete its folder)
#   --init CKPT    start every variant from this checkpoint where names and shapes match
#                  (train.py fit --init); without it they start from scratch (seed 1)
#   --steps S      optimizer steps per variant (default 30; batch size 2: 2 S windows), then one
#                  validation on ROOT/val
#   --threads T    torch threads (default 2)
#
# Then `train.py report --ablation-runs DIR` evaluates them. DIR/ablation.log gets the commands
# and wall times.
set -eo pipefail
export PATH=/usr/sbin:/usr/bin:/sbin:/bin
unset PYENV_VERSION PYTHONPATH
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"

data="" out="" init="" steps=30 threads=2
while [ $# -gt 0 ]; do
  case "$1" in
    --data) data=$2; shift ;;
    --out) out=$2; shift ;;
    --init) init=$(realpath "$2"); shift ;;
    --steps) steps=$2; shift ;;
    --threads) threads=$2; shift ;;
    -h | --help) sed -n '2,19p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "ablation.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
  esac
  shift
done
[ -d "$data/train" ] && [ -d "$data/val" ] || { echo "ablation.sh: --data ROOT needs ROOT/train and ROOT/val" >&2; exit 2; }
[ -n "$out" ] || { echo "ablation.sh: --out DIR is required" >&2; exit 2; }
mkdir -p "$out"

if [ -z "$INSMOS_VENV" ]; then
  INSMOS_VENV=$(scripts/setup.sh --no-apt | tail -n 1)
  INSMOS_VENV=${INSMOS_VENV#INSMOS_VENV=}
fi
py="$INSMOS_VENV/bin/python"
init_args=()
[ -z "$init" ] || init_args=(--init "$init")

for config in training/configs/ablation_*.json; do
  name=$(basename "$config" .json)
  run="$out/$name"
  if [ -f "$run/best.pt" ]; then
    echo "ablation: $name already trained ($run/best.pt)"
    continue
  fi
  rm -rf "$run"
  # one epoch of exactly `steps` batches, then the validation: the same budget for every variant
  cmd=("$py" training/train.py fit --config "$name" --train "$data/train" --val "$data/val" --out "$run"
       "${init_args[@]}" --threads "$threads" --max-steps "$steps" --quiet
       --set train.epochs=1 "train.epoch_windows=$((2 * steps))" train.batch_size=2 train.seed=1)
  echo "ablation: ${cmd[*]}" | tee -a "$out/ablation.log"
  start=$(date +%s)
  OMP_WAIT_POLICY=PASSIVE "${cmd[@]}"
  echo "ablation: $name took $(( $(date +%s) - start )) s" | tee -a "$out/ablation.log"
done
