"""Training: a tiny run that learns a short simulated sequence, resume, and a 2-process DDP run."""
import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from insmos_train.dataset import WindowDataset, moving_share
from insmos_train.config import load_config
from insmos_train.export import export_model, exported_tensors, load_any, load_checkpoint, load_exported
from insmos_train.fit import fit, inherit_calibration, warm_start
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


def test_warm_start_from_an_exported_model(tmp_path, tiny_cfg):
    """`fit --init models/default.json`: an exported model's tensors (no num_batches_tracked) are
    copied into a freshly initialised model of the same config."""
    torch.manual_seed(3)
    source = InsMOS(tiny_cfg)
    json_path, _ = export_model(source, tmp_path / "exported.json")
    torch.manual_seed(4)
    target = InsMOS(tiny_cfg)
    exported = exported_tensors(source)
    assert not all(torch.equal(target.state_dict()[k], v) for k, v in exported.items())
    counts = warm_start(target, json_path)
    assert counts == dict(copied=len(exported), converted=0, total=len(target.state_dict()))
    state = target.state_dict()
    assert all(torch.equal(state[k], v) for k, v in exported.items())


def test_warm_start_copies_the_tensors_whose_names_and_shapes_match(tmp_path, sim_vlp16, tiny_cfg):
    """An ablation variant (no instance layers: the fusion layers fed by the instance one-hots
    change their input width) takes everything else from a trained checkpoint."""
    cfg = dict(tiny_cfg, train=dict(tiny_cfg["train"], epochs=1))
    fit(cfg, [sim_vlp16], [], tmp_path / "base", progress=False, max_steps=1)
    base = load_checkpoint(tmp_path / "base" / "best.pt", map_location="cpu")["model"]
    variant = InsMOS(dict(tiny_cfg, fusion=dict(tiny_cfg["fusion"], instance_levels=[])))
    fresh = {k: v.clone() for k, v in variant.state_dict().items()}
    counts = warm_start(variant, tmp_path / "base" / "best.pt")
    state = variant.state_dict()
    same = [k for k in state if k in base and base[k].shape == state[k].shape]
    assert 0 < counts["copied"] == len(same) < counts["total"] and counts["converted"] == 0
    for k in same:
        assert torch.equal(state[k], base[k]), k
    for k in set(state) - set(same):
        assert torch.equal(state[k], fresh[k]), k  # left as initialised
    motion = [k for k in same if k.startswith("motion_net.")]
    assert motion and all(torch.equal(state[k], base[k]) for k in motion)


def test_a_frozen_module_keeps_its_weights_and_batch_norm_statistics(tmp_path, sim_vlp16, tiny_cfg):
    """train.freeze=detector (adapting on autolabels keeps the shipped boxes): after a step from an
    exported model the detector's tensors, BatchNorm statistics included, are the model's, and
    MotionNet has learnt."""
    torch.manual_seed(5)
    start, _ = export_model(InsMOS(tiny_cfg).eval(), tmp_path / "start.json")
    cfg = dict(tiny_cfg, train=dict(tiny_cfg["train"], epochs=1, freeze="detector"))
    fit(cfg, [sim_vlp16], [], tmp_path / "run", progress=False, max_steps=1, init=str(start))
    before = load_exported(start).state_dict()
    after = load_checkpoint(tmp_path / "run" / "last.pt", map_location="cpu")["model"]
    detector = [k for k in before if k.startswith("detector.") and before[k].is_floating_point()]
    assert any("running_mean" in k for k in detector)
    for k in detector:
        assert torch.equal(after[k], before[k]), k
    assert any(not torch.equal(after[k], before[k]) for k in before if k.startswith("motion_net.") and k.endswith("weight"))
    with pytest.raises(ValueError, match="freezable"):
        fit(dict(tiny_cfg, train=dict(tiny_cfg["train"], freeze=["backbone"])), [sim_vlp16], [], tmp_path / "bad",
            progress=False, max_steps=1)


def test_a_fine_tune_of_an_exported_model_starts_with_its_calibration(tmp_path, sim_vlp16, tiny_cfg):
    """fit --init M.json: the checkpoint (and so its export) labels with M's decision rule,
    refinement values and min_box_score, not by argmax, and says where they came from; a key
    given with --set stays the caller's; a .pt init (no calibration) leaves the config alone."""
    torch.manual_seed(5)
    start, _ = export_model(InsMOS(tiny_cfg).eval(), tmp_path / "start.json")
    header = json.loads(start.read_text())
    header["config"]["decision"] = dict(rule="threshold", moving_threshold=0.8, motion_head_weight=0.5)
    header["config"]["refinement"].update(beta0=0.9, theta1=4, alpha_static=0.6)
    header["config"]["detector"]["min_box_score"] = [0.35, 0.4, 0.2]
    start.write_text(json.dumps(header))
    cfg = dict(tiny_cfg, train=dict(tiny_cfg["train"], epochs=1))
    fit(json.loads(json.dumps(cfg)), [sim_vlp16], [], tmp_path / "run", progress=False, max_steps=1, init=str(start))
    state = load_checkpoint(tmp_path / "run" / "last.pt", map_location="cpu")
    assert state["info"]["calibration_inherited_from"] == "start.json"
    exported, _ = export_model(load_any(tmp_path / "run" / "last.pt"), tmp_path / "fine.json")
    fine = json.loads(exported.read_text())["config"]
    assert fine["decision"] == header["config"]["decision"]
    assert {k: fine["refinement"][k] for k in ("beta0", "theta1", "alpha_static")} == dict(beta0=0.9, theta1=4, alpha_static=0.6)
    assert fine["detector"]["min_box_score"] == [0.35, 0.4, 0.2]
    assert fine["refinement"]["alpha0"] == tiny_cfg["refinement"]["alpha0"]  # what calibrate does not choose stays
    mine = dict(rule="threshold", moving_threshold=0.6, motion_head_weight=0.0)
    explicit = dict(json.loads(json.dumps(cfg)), decision=mine)  # as --set decision=... gives it
    assert inherit_calibration(explicit, start, explicit=["decision"]) == "start.json"
    assert explicit["decision"] == mine
    assert explicit["detector"]["min_box_score"] == [0.35, 0.4, 0.2]
    untouched = json.loads(json.dumps(cfg))
    assert inherit_calibration(untouched, tmp_path / "run" / "last.pt") is None and untouched == cfg


def test_warm_start_converts_centred_temporal_taps_to_causal_ones(tmp_path, tiny_cfg):
    """tiny -> tiny-stream: the block convs' 3x3x3x3 centred kernels (t offsets -1, 0, +1; x
    fastest, t slowest) become 3x3x3x2 causal ones (t offsets -1, 0): their first 2 x 27 taps;
    every other tensor has the same shape and is copied."""
    torch.manual_seed(3)
    json_path, _ = export_model(InsMOS(tiny_cfg), tmp_path / "centred.json")
    source = exported_tensors(load_exported(json_path))
    target = InsMOS(load_config("tiny-stream"))
    counts = warm_start(target, json_path)
    state = target.state_dict()
    blocks = [k for k in state if k.startswith("motion_net.") and ".block.conv" in k and k.endswith("conv.weight")]
    assert len(blocks) == 12 and counts == dict(copied=len(source) - 12, converted=12, total=len(state))
    for k in blocks:
        assert source[k].shape[0] == 81 and state[k].shape[0] == 54
        assert torch.equal(state[k], source[k][:54]), k
    for k in set(source) - set(blocks):
        assert torch.equal(state[k], source[k]), k
    # a kernel whose taps are not a subset of the source's (5 in x) is left as initialised
    wide = InsMOS(load_config("tiny-stream", ["motion_net.block_kernel=[5,3,3,2]"]))
    assert warm_start(wide, json_path)["converted"] == 0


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


def _window_lengths(dataset, count):
    return [len(set(dataset[index % len(dataset)]["coords4d"][:, 3].tolist())) for index in range(count)]


def test_partial_windows_train_the_scans_after_a_start(sim_vlp16, tiny_cfg):
    """train.partial_window_share of the training windows keep only their newest k < N scans (k
    uniform in 1 .. N - 1); evaluation windows and the default (share 0) stay full."""
    n = tiny_cfg["window"]["n_scans"]
    cfg = dict(tiny_cfg, train=dict(tiny_cfg["train"], augment=False, partial_window_share=1.0))
    lengths = _window_lengths(WindowDataset([sim_vlp16], cfg, train=True), 24)
    assert set(lengths) == set(range(1, n)), lengths
    assert set(_window_lengths(WindowDataset([sim_vlp16], cfg, train=False), 6)) == {n}
    full = dict(tiny_cfg, train=dict(tiny_cfg["train"], augment=False))
    assert full["train"]["partial_window_share"] == 0.0
    assert set(_window_lengths(WindowDataset([sim_vlp16], full, train=True), 6)) == {n}
    half = dict(tiny_cfg, train=dict(tiny_cfg["train"], augment=False, partial_window_share=0.5))
    assert 3 <= _window_lengths(WindowDataset([sim_vlp16], half, train=True), 24).count(n) <= 21
