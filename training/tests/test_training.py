"""Training: a tiny run that learns a short simulated sequence, resume, and a 2-process DDP run."""
import csv
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from insmos_train.dataset import WindowDataset, moving_share
from insmos_train.export import load_checkpoint
from insmos_train.fit import fit, warm_start
from insmos_train.network import InsMOS

TRAIN_PY = Path(__file__).resolve().parents[1] / "train.py"


@pytest.mark.slow
def test_tiny_model_learns_a_short_sequence(tmp_path, sim_vlp16, tiny_cfg):
    """Trained and validated on the same short sequence: moving IoU clearly above a trivial predictor
    (all static: 0; all moving: the moving share, a few percent)."""
    torch.manual_seed(0)
    epochs = 10
    cfg = dict(tiny_cfg, train=dict(tiny_cfg["train"], epochs=epochs, augment=False, train_stride=3, val_stride=3),
               loss=dict(tiny_cfg["loss"], moving_weight=10.0))
    result = fit(cfg, [sim_vlp16], [sim_vlp16], tmp_path / "run", progress=False)
    ious = [row["val_moving_iou"] for row in result["history"]]
    # predicting every point moving scores the moving share; predicting none scores 0
    trivial = moving_share(WindowDataset([sim_vlp16], cfg, train=False, stride=3))
    assert max(ious) > max(0.1, 5 * trivial), (ious, trivial)
    assert ious[-1] > 3 * ious[0]
    rows = list(csv.DictReader((tmp_path / "run" / "log.csv").open()))
    assert len(rows) == epochs and float(rows[-1]["train_loss"]) < float(rows[0]["train_loss"])
    assert (tmp_path / "run" / "best.pt").exists() and (tmp_path / "run" / "last.pt").exists()


def test_resume_continues_from_the_last_epoch(tmp_path, sim_vlp16, tiny_cfg):
    cfg = dict(tiny_cfg, train=dict(tiny_cfg["train"], epochs=1))
    fit(cfg, [sim_vlp16], [], tmp_path / "run", progress=False, max_steps=2)
    cfg = dict(tiny_cfg, train=dict(tiny_cfg["train"], epochs=2))
    result = fit(cfg, [sim_vlp16], [], tmp_path / "run", resume=True, progress=False, max_steps=2)
    assert [row["epoch"] for row in result["history"]] == [1]


def test_warm_start_copies_the_tensors_whose_names_and_shapes_match(tmp_path, sim_vlp16, tiny_cfg):
    """An ablation variant (no instance layers: the fusion layers fed by the instance one-hots
    change their input width) takes everything else from a trained checkpoint."""
    cfg = dict(tiny_cfg, train=dict(tiny_cfg["train"], epochs=1))
    fit(cfg, [sim_vlp16], [], tmp_path / "base", progress=False, max_steps=1)
    base = load_checkpoint(tmp_path / "base" / "best.pt", map_location="cpu")["model"]
    variant = InsMOS(dict(tiny_cfg, fusion=dict(tiny_cfg["fusion"], instance_levels=[])))
    fresh = {k: v.clone() for k, v in variant.state_dict().items()}
    copied, total = warm_start(variant, tmp_path / "base" / "best.pt")
    state = variant.state_dict()
    same = [k for k in state if k in base and base[k].shape == state[k].shape]
    assert 0 < copied == len(same) < total
    for k in same:
        assert torch.equal(state[k], base[k]), k
    for k in set(state) - set(same):
        assert torch.equal(state[k], fresh[k]), k  # left as initialised
    motion = [k for k in same if k.startswith("motion_net.")]
    assert motion and all(torch.equal(state[k], base[k]) for k in motion)


@pytest.mark.slow
def test_ddp_two_processes_on_cpu(tmp_path, sim_vlp16):
    torchrun = shutil.which("torchrun", path=os.path.dirname(sys.executable))
    assert torchrun, "torchrun comes with torch"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [torchrun, "--standalone", "--nproc_per_node", "2", str(TRAIN_PY), "fit", "--config", "tiny",
           "--train", str(sim_vlp16), "--val", str(sim_vlp16), "--out", str(tmp_path / "ddp"), "--quiet",
           "--max-steps", "2", "--set", "train.epochs=1", "train.val_stride=4", "--device", "cpu"]
    run = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "2 process(es)" in run.stdout
    assert (tmp_path / "ddp" / "best.pt").exists()


def test_warm_start_from_an_exported_model(tmp_path, tiny_cfg):
    """fit --init models/default.json: an exported .json (+ .safetensors) starts a fine-tune."""
    import torch

    from insmos_train.export import export_model
    from insmos_train.fit import warm_start
    from insmos_train.network import InsMOS

    torch.manual_seed(3)
    source = InsMOS(tiny_cfg).eval()
    json_path, _ = export_model(source, tmp_path / "m.json", {})
    torch.manual_seed(4)
    target = InsMOS(tiny_cfg)
    copied, total = warm_start(target, json_path)
    assert copied == total
    for name, tensor in source.state_dict().items():
        assert torch.equal(target.state_dict()[name], tensor), name
