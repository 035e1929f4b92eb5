"""The assembled network: shapes on a simulated window, decoding, targets, export -> reload."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from insmos_train import box_ops
from insmos_train.config import load_config
from insmos_train.dataset import WindowDataset
from insmos_train.export import export_model, load_exported, write_fixtures
from insmos_train.losses import detection_targets, total_loss
from insmos_train.network import InsMOS
from insmos_train.scan_window import collate
from insmos_train.segmenter import Segmenter

from conftest import randomise_batch_norm


@pytest.fixture(scope="module")
def window(sim_vlp16, tiny_cfg):
    ds = WindowDataset([sim_vlp16], tiny_cfg, train=False)
    return collate([ds[len(ds) - 1]])


def test_forward_shapes_on_a_simulated_window(window, tiny_cfg):
    torch.manual_seed(0)
    model = InsMOS(tiny_cfg).eval()
    with torch.no_grad():
        out = model(window)
    n = len(window["points"])
    assert out["motion_logits"].shape == (n, 3) and out["logits"].shape == (n, 3)
    assert out["heatmap"].shape == (1, 3, 250, 300) and out["codes"].shape == (1, 8, 250, 300)
    assert out["bev"].shape == (1, tiny_cfg["detector"]["out_width"] * 2, 125, 150)
    strides = [lvl.stride for lvl in out["levels"]]
    assert strides == [(1, 1, 1), (2, 2, 2), (4, 4, 4), (8, 8, 8), (8, 8, 16)]
    assert [f.stride for f in out["fused"]] == [(8, 8, 8), (4, 4, 4), (2, 2, 2), (1, 1, 1), (1, 1, 1)]
    # points outside the detection range have all-zero logits (static)
    outside = out["point_voxel"] < 0
    assert torch.all(out["logits"][outside] == 0)


@pytest.mark.parametrize("name", ["paper", "lite"])
def test_configs_build_and_count(name):
    model = InsMOS(load_config(name))
    params = sum(p.numel() for p in model.parameters())
    if name == "paper":
        assert 6.0e6 < params < 7.0e6  # DESIGN: about 6.5 M
        assert sum(p.numel() for p in model.motion_net.parameters()) == pytest.approx(0.46e6, rel=0.05)


def test_losses_are_finite_and_backpropagate(window, tiny_cfg):
    torch.manual_seed(0)
    model = InsMOS(tiny_cfg)
    window = dict(window, mos=window["mos"], boxes=window["boxes"])
    out = model(window)
    loss, parts = total_loss(out, window, tiny_cfg)
    loss.backward()
    assert torch.isfinite(loss) and set(parts) == {"motion", "cls", "reg", "mos"}
    assert all(p.grad is not None for p in model.parameters())


def test_autolabelled_windows_take_no_detection_loss(window, tiny_cfg, sim_vlp16, tmp_path):
    """Autolabel boxes only the moving tracks: such a window must not teach the detector's heads
    (the parked cars would be learnt as background), and the rest of the loss stays."""
    torch.manual_seed(0)
    model = InsMOS(tiny_cfg)
    autolabelled = dict(window, boxes=[dict(b, complete=False) for b in window["boxes"]])
    _, full = total_loss(model(window), window, tiny_cfg)
    loss, parts = total_loss(model(autolabelled), autolabelled, tiny_cfg)
    assert full["cls"] > 0 and parts["cls"] == 0 and parts["reg"] == 0 and parts["motion"] == full["motion"]
    loss.backward()
    for head in (model.detector.head.heatmap, model.detector.head.box):
        assert head.weight.grad is None or torch.count_nonzero(head.weight.grad) == 0
    # the flag comes from the sequence: autolabel's output folder has autolabel.json
    from insmos_train.data.kitti import Sequence
    assert Sequence(sim_vlp16).boxes_complete
    marked = tmp_path / "auto"
    marked.mkdir()
    for entry in Path(sim_vlp16).iterdir():
        (marked / entry.name).symlink_to(entry)
    (marked / "autolabel.json").write_text("{}\n")
    assert not Sequence(marked).boxes_complete


def test_decoding_places_a_box_where_the_heatmap_peaks(tiny_cfg):
    det = tiny_cfg["detector"]
    heat = torch.full((3, 250, 300), -10.0)
    codes = torch.zeros(8, 250, 300)
    heat[0, 100, 200] = 5.0
    codes[:, 100, 200] = torch.tensor([0.5, 0.25, -1.0, np.log(4.0), np.log(2.0), np.log(1.5), 1.0, 0.0])
    out = box_ops.decode_heads(heat, codes, det)
    assert out["labels"].tolist() == [0]
    x, y = (200 + 0.5) * 0.4 - 60, (100 + 0.25) * 0.4 - 50
    assert np.allclose(out["boxes"][0], [x, y, -1.0, 4.0, 2.0, 1.5, np.pi / 2], atol=1e-5)


def test_targets_peak_at_object_centres(tiny_cfg):
    boxes = dict(boxes=np.array([[10.1, -5.3, -1, 4, 2, 1.5, 0.2]]), labels=np.array([0]))
    t = detection_targets([boxes], tiny_cfg["detector"], tiny_cfg["loss"])
    col, row = int((10.1 + 60) / 0.4), int((-5.3 + 50) / 0.4)
    assert t["heatmap"][0, 0, row, col] == 1.0 and t["heatmap"].sum() > 1
    assert t["index"].tolist() == [row * 300 + col]
    assert torch.allclose(t["codes"][0, 3:6], torch.log(torch.tensor([4.0, 2.0, 1.5])))


def test_every_box_peaks_in_the_heatmap_and_only_the_regression_stops_at_max_objects(tiny_cfg):
    """A crowded scan: 12 boxes with max_objects 5. The focal loss must not learn the last 7 as
    background, so each one has its peak; the regression keeps the first 5 (a memory bound)."""
    loss_cfg = dict(tiny_cfg["loss"], max_objects=5)
    centres = [(-40.0 + 7.0 * k, 10.0 * (k % 2)) for k in range(12)]
    boxes = dict(boxes=np.array([[x, y, -1, 4, 2, 1.5, 0.0] for x, y in centres]), labels=np.array([k % 3 for k in range(12)]))
    t = detection_targets([boxes], tiny_cfg["detector"], loss_cfg)
    for k, (x, y) in enumerate(centres):
        col, row = int((x + 60) / 0.4), int((y + 50) / 0.4)
        assert t["heatmap"][0, k % 3, row, col] == 1.0, k
    assert len(t["index"]) == 5 and t["codes"].shape == (5, 8)


def test_export_reload_gives_identical_outputs(tmp_path, window, tiny_cfg):
    torch.manual_seed(1)
    model = InsMOS(tiny_cfg)
    # give BN non-trivial statistics so that the reload of stored BN is really exercised
    model.train()
    with torch.no_grad():
        model(window)
    model.eval()
    json_path, st_path = export_model(model, tmp_path / "m.json", dict(note="test"))
    header = json.loads(json_path.read_text())
    assert header["format"] == "insmos-model" and header["version"] == 1
    assert header["tensors"]["motion_net.stem.conv.weight"] == [27, 1, 4]
    reloaded = load_exported(json_path)
    with torch.no_grad():
        a, b = model(window), reloaded(window)
    assert torch.equal(a["logits"], b["logits"]) and torch.equal(a["heatmap"], b["heatmap"])


def test_corrupt_exports_name_the_problem(tmp_path, tiny_cfg):
    json_path, _ = export_model(InsMOS(tiny_cfg), tmp_path / "m.json")
    header = json.loads(json_path.read_text())
    header["version"] = 99
    (tmp_path / "v.json").write_text(json.dumps(header))
    with pytest.raises(ValueError, match="version 99"):
        load_exported(tmp_path / "v.json")
    header["version"] = 1
    header["config"]["motion_net"]["enc_widths"] = [5, 4, 8, 8]
    (tmp_path / "w.json").write_text(json.dumps(header))
    with pytest.raises(ValueError, match="motion_net.stem.conv.weight"):
        load_exported(tmp_path / "w.json")


def test_segmenter_answers_every_point_and_drops_invalid_ones(sim_vlp16, tiny_cfg):
    from insmos_train.data.kitti import Sequence

    seq = Sequence(sim_vlp16)
    seg = Segmenter(InsMOS(tiny_cfg))
    pts = seq.scan(0).copy()
    pts[:10, 0] = np.nan
    result = seg.process(pts, seq.pose(0), seq.time(0))
    assert len(result.moving) == len(pts) and (~result.valid).sum() == 10
    assert not result.moving[:10].any()
    empty = seg.process(np.zeros((0, 4), np.float32), seq.pose(1), seq.time(1))
    assert len(empty.moving) == 0


def test_only_full_windows_join_the_refinement_history(sim_vlp16, tiny_cfg):
    """Partial windows (a start, a reset) are answered but never feed rule 3 (refinement.py)."""
    from insmos_train.data.kitti import Sequence

    seq = Sequence(sim_vlp16)
    seg = Segmenter(InsMOS(tiny_cfg).eval())
    n = seg.window.n_scans
    assert n > 1
    for i in range(n):
        result = seg.process(seq.scan(i), seq.pose(i), seq.time(i))
        assert result.window_scans == i + 1
        assert len(seg.refiner.history) == (1 if i == n - 1 else 0)
    seg.process(seq.scan(0), seq.pose(0), seq.time(0))  # a stamp back in time: reset, a partial window again
    assert len(seg.refiner.history) == 0


def test_fixtures_hold_every_stage(tmp_path, sim_vlp16, tiny_cfg):
    out = write_fixtures(InsMOS(tiny_cfg), sim_vlp16, tmp_path, last_scan=3)
    names = json.loads((out / "fixtures.json").read_text())["tensors"]
    for key in ["input.coords4d", "motion_net.out.feats", "detector.encoder.conv4.feats", "detector.bev",
                "detector.head.0", "detector.boxes", "fusion.fuse1.feats", "fusion.classifier.feats",
                "output.logits", "output.moving"]:
        assert key in names, key


@pytest.mark.parametrize("name", ["tiny", "lite", "tiny-stream"])
def test_pruned_network_equals_the_full_one(sim_vlp16, name):
    """Exact pruning (motion_net.py): the current scan's logits and labels are those of the
    unpruned network, and the pruned pass computes fewer MotionNet sites."""
    cfg = load_config(name)
    ds = WindowDataset([sim_vlp16], cfg, train=False)
    batch = collate([ds[len(ds) - 1], ds[len(ds) - 3]])  # two full windows in one batch
    torch.manual_seed(3)
    model = InsMOS(cfg).eval()
    randomise_batch_norm(model)
    with torch.no_grad():
        full, pruned = model(batch, prune=False), model(batch, prune=True)
    for key in ("motion_logits", "logits"):
        assert torch.allclose(pruned[key], full[key], atol=1e-5, rtol=0), key
        assert torch.equal(pruned[key].argmax(1), full[key].argmax(1)), key
    current = batch["coords4d"][:, -1] == 0
    assert len(pruned["motion_sites"]) == int(current.sum()) < len(full["motion_sites"])


def test_pruned_gradients_equal_the_full_ones(window, tiny_cfg):
    """The loss reads only the current scan's outputs, so pruning leaves every gradient unchanged
    (BatchNorm in eval mode: in training mode its batch statistics cover the computed sites)."""
    grads = []
    for prune in (False, True):
        torch.manual_seed(0)
        model = InsMOS(tiny_cfg).eval()
        randomise_batch_norm(model)
        out = model(window, prune=prune)
        loss = torch.nn.functional.cross_entropy(out["motion_logits"], torch.arange(len(out["motion_logits"])) % 3)
        loss.backward()
        grads.append({n: p.grad.clone() for n, p in model.motion_net.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys() and grads[0]
    for n in grads[0]:
        assert torch.allclose(grads[0][n], grads[1][n], atol=1e-6, rtol=1e-4), n


def test_pruning_plan_widens_by_each_blocks_temporal_reach():
    from insmos_train.motion_net import plan_depths

    plan = plan_depths(0, block_reach=1)
    assert plan["up"] == [4, 2, 0] and plan["up_in"] == [6, 4, 2]
    assert plan["level"] == [12, 10, 8, 6]  # the encoder's first levels need the whole window
    assert plan_depths(None, 1)["level"] == [None] * 4
    assert plan_depths(0, 0)["level"] == [0, 0, 0, 0]  # k_t = 1 everywhere: one scan suffices
