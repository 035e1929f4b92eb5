"""The streaming MotionNet's semantics (issue 15, lever 4; docs/DESIGN.md "Streaming MotionNet"):
odometry-frame cells, causal kernels, the anchor, the window check, offline = online."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from insmos_train.config import load_config
from insmos_train.data.kitti import Sequence
from insmos_train.dataset import WindowDataset
from insmos_train.decision import head_probability
from insmos_train.export import load_exported
from insmos_train.motion_net import MotionNet, past_reach, window_tensor
from insmos_train.network import InsMOS
from insmos_train.scan_window import (ODOMETRY_ANCHOR_STEP, aligned, collate, odometry_anchor, odometry_cells,
                                      stack_window, window_cells, window_sample)
from insmos_train.segmenter import Segmenter

from conftest import randomise_batch_norm

TRAINING = Path(__file__).resolve().parents[1]


def _random_model(cfg, seed):
    torch.manual_seed(seed)
    model = InsMOS(cfg).eval()
    randomise_batch_norm(model)
    return model


@pytest.fixture(scope="module")
def stream_cfg():
    return load_config("tiny-stream")


@pytest.fixture(scope="module")
def motion_net(stream_cfg):
    torch.manual_seed(7)
    net = MotionNet(stream_cfg["motion_net"]).eval()
    randomise_batch_norm(net)
    return net


def _logits(net, cells: np.ndarray) -> dict:
    """{(x, y, z, t): logits} of an unpruned pass over one window's cells."""
    c = torch.from_numpy(np.unique(cells, axis=0))
    x = window_tensor(torch.cat([torch.zeros(len(c), 1, dtype=torch.long), c], 1))
    with torch.no_grad():
        out = net(x)
    coords = out.coords[:, 1:].tolist()
    return {tuple(k): v for k, v in zip(coords, out.feats)}


def _absolute(cells: np.ndarray, scans, cfg) -> np.ndarray:
    """Odometry cells without the window's anchor."""
    out = cells.copy()
    out[:, :3] += odometry_anchor(scans[0][1].pose, cfg["motion_net"]["voxel_size"])
    return out


def test_a_past_scans_odometry_cells_are_the_same_in_consecutive_windows(sim_vlp16, stream_cfg):
    ds = WindowDataset([sim_vlp16], stream_cfg, train=False)
    cfg = stream_cfg["motion_net"]
    per_window = []
    for i in (13, 14):
        scans, _, _ = ds.load(0, i)
        points, t = stack_window(aligned(scans))
        cells = window_cells(points, t, scans, cfg)
        sensor = window_cells(points, t, scans, dict(cfg, frame="sensor"))
        anchor = odometry_anchor(scans[0][1].pose, cfg["voxel_size"])
        assert np.all(anchor % ODOMETRY_ANCHOR_STEP == 0)
        rows = t == -(i - 10)  # scan 10: j = 3, then j = 4
        per_window.append((_absolute(cells, scans, stream_cfg)[rows, :3], sensor[rows, :3]))
    (odo_a, sensor_a), (odo_b, sensor_b) = per_window
    assert len(odo_a) > 100 and np.array_equal(odo_a, odo_b)
    assert not np.array_equal(sensor_a, sensor_b)  # the ego moves: in the sensor frame the cells move with it


def test_anchors_a_multiple_of_8_cells_apart_give_identical_logits(sim_vlp16, stream_cfg, motion_net):
    scans, _, _ = WindowDataset([sim_vlp16], stream_cfg, train=False).load(0, 15)
    points, t = stack_window(aligned(scans))
    cells = window_cells(points, t, scans, stream_cfg["motion_net"])
    base = _logits(motion_net, cells)
    for shift, same in (((8, -16, 24), True), ((1, 0, 0), False)):
        moved = cells.copy()
        moved[:, :3] += np.array(shift)
        logits = _logits(motion_net, moved)
        back = {(x - shift[0], y - shift[1], z - shift[2], tt): v for (x, y, z, tt), v in logits.items()}
        assert back.keys() == base.keys()
        diff = max(float((back[k] - base[k]).abs().max()) for k in base)
        assert (diff == 0.0) if same else (diff > 1e-3), (shift, diff)


@pytest.mark.parametrize("name,causal", [("tiny-stream", True), ("tiny", False)])
def test_later_scans_change_no_feature_of_earlier_slices_of_a_causal_pass(sim_vlp16, name, causal):
    """Scans 2..12 through a causal MotionNet, then scans 2..14 (the same cells, 2 scans later in
    time): every site of the first window keeps its logits. A centred model is the control."""
    cfg = load_config(name)
    torch.manual_seed(7)
    net = MotionNet(cfg["motion_net"]).eval()
    randomise_batch_norm(net)
    stream = dict(cfg["motion_net"], frame="odometry")
    ds = WindowDataset([sim_vlp16], cfg, train=False, full_windows_only=False)
    windows = []
    for current, n in ((12, 11), (14, 13)):  # both start at scan 2
        scans, _, _ = ds.load(0, current, n)
        points, t = stack_window(aligned(scans))
        cells = _absolute(window_cells(points, t, scans, stream), scans, cfg)
        cells[:, 3] += current  # t = -j becomes the scan index current - j, the same in both windows
        windows.append(_logits(net, cells))
    early, late = windows
    assert early.keys() <= late.keys() and len(late) > len(early)
    diff = max(float((late[k] - early[k]).abs().max()) for k in early)
    assert (diff < 1e-5) if causal else (diff > 1e-3), diff


def test_a_causal_model_needs_its_past_reach_in_the_window(stream_cfg):
    assert past_reach(stream_cfg["motion_net"]) == 12 and stream_cfg["window"]["n_scans"] == 13
    with pytest.raises(ValueError, match=r"reaches 12 scans back: window.n_scans must be >= 13 \(it is 12\)"):
        InsMOS(load_config("tiny-stream", ["window.n_scans=12"]))
    with pytest.raises(ValueError, match="even temporal size needs motion_net.causal"):
        InsMOS(load_config("tiny-stream", ["motion_net.causal=false"]))


def test_an_unknown_frame_is_named(stream_cfg):
    with pytest.raises(ValueError, match=r"motion_net.frame: unknown value 'world'"):
        InsMOS(load_config("tiny-stream", ["motion_net.frame=world"]))


@pytest.mark.parametrize("name", ["tiny", "tiny-stream"])
def test_offline_and_online_windows_give_the_same_logits(sim_vlp16, name):
    """WindowDataset (scan i and i - j) and the Segmenter's ScanWindow (stamps) build the same
    cells on a regularly timed sequence, hence the same network outputs."""
    cfg = load_config(name)
    model = _random_model(cfg, 5)
    ds = WindowDataset([sim_vlp16], cfg, train=False)
    _, last = ds.items[-1]
    offline = ds[len(ds) - 1]
    seq = Sequence(sim_vlp16)
    seg = Segmenter(model, refine=False)
    for i in range(last + 1):
        result = seg.process(seq.scan(i), seq.pose(i), seq.time(i))
    online = [s[1] for s in seg.window.scans()]
    assert len(online) == cfg["window"]["n_scans"]
    with torch.no_grad():
        out = model(collate([offline]))
    probability = torch.stack([head_probability(out["logits"]), head_probability(out["motion_logits"])], 1).numpy()
    assert np.array_equal(offline["points"], online[0].points)
    assert np.allclose(result.head_probability[result.valid], probability, atol=1e-6, rtol=0)


def test_a_tiny_stream_model_survives_export_and_reload(tmp_path, sim_vlp16, stream_cfg):
    out = tmp_path / "stream.json"
    subprocess.run([sys.executable, str(TRAINING / "train.py"), "init", "--config", "tiny-stream", "--out", str(out)],
                   check=True, capture_output=True)
    model = load_exported(out)
    assert model.cfg["motion_net"]["causal"] is True and model.cfg["motion_net"]["frame"] == "odometry"
    assert model.motion_net.down[0].block.conv1.conv.weight.shape[0] == 3 * 3 * 3 * 2
    ds = WindowDataset([sim_vlp16], model.cfg, train=False)
    batch = collate([ds[len(ds) - 1]])
    fresh = InsMOS(stream_cfg).eval()
    fresh.load_state_dict(model.state_dict())
    with torch.no_grad():
        a, b = model.eval()(batch), fresh(batch)
    assert torch.equal(a["logits"], b["logits"])


def test_motion_loss_scans_is_checked(stream_cfg):
    from insmos_train.losses import motion_loss_scans

    assert motion_loss_scans(stream_cfg) == "current"
    assert motion_loss_scans(load_config("tiny-stream", ["train.motion_loss_scans=window"])) == "window"
    with pytest.raises(ValueError, match="unknown value 'all'"):
        motion_loss_scans(load_config("tiny-stream", ["train.motion_loss_scans=all"]))
    with pytest.raises(ValueError, match="needs a causal MotionNet"):
        motion_loss_scans(load_config("tiny", ["train.motion_loss_scans=window"]))


def test_window_loss_reads_every_scans_streaming_logits(sim_vlp16):
    """train.motion_loss_scans = window: the dataset labels every window point, and the unpruned
    causal pass gives each past scan the logits that scan gets as the current one of a window that
    starts at the same first scan (a stream started there)."""
    cfg = load_config("tiny-stream", ["train.motion_loss_scans=window"])
    model = _random_model(cfg, 2)
    ds = WindowDataset([sim_vlp16], cfg, train=False)
    _, last = ds.items[-1]
    sample = ds[len(ds) - 1]
    batch = collate([sample])
    scans, _, _ = ds.load(0, last)
    sizes = [len(f.points) for _, f in scans]
    assert len(sample["window_mos"]) == sum(sizes) and torch.equal(sample["window_mos"][: sizes[0]], sample["mos"])
    past = sum(sizes[:3])  # scan last - 3 starts here
    with torch.no_grad():
        full = model(batch, prune=False)
        assert torch.equal(full["window_motion_logits"][: sizes[0]], full["motion_logits"])
        scans3, mos3, _ = ds.load(0, last - 3, cfg["window"]["n_scans"] - 3)  # the same first scan
        assert np.array_equal(mos3[: sizes[3]], sample["window_mos"][past: past + sizes[3]].numpy())
        stream = model(collate([window_sample(scans3, cfg["motion_net"])]))["motion_logits"]
    assert torch.allclose(full["window_motion_logits"][past: past + sizes[3]], stream, atol=1e-5, rtol=0)


def test_fit_with_the_window_loss_takes_a_step(tmp_path, sim_vlp16):
    from insmos_train.fit import fit

    cfg = load_config("tiny-stream", ["train.motion_loss_scans=window", "train.epochs=1"])
    result = fit(cfg, [sim_vlp16], [], tmp_path / "run", progress=False, max_steps=1)
    row = result["history"][0]
    assert row["steps"] == 1 and np.isfinite(row["train_loss"]) and row["train_motion"] > 0


def test_augmented_odometry_cells_move_with_the_augmented_points(sim_vlp16, stream_cfg):
    """Training augmentation (flip, turn, scale about the current sensor) moves the odometry cells
    as it moves the points the detector sees: the current scan's cells are those of its augmented
    points through the current pose."""
    from insmos_train.dataset import augment

    ds = WindowDataset([sim_vlp16], stream_cfg, train=False)
    scans, _, _ = ds.load(0, 15)
    points, t = stack_window(aligned(scans))
    moved, _, transform = augment(points, np.zeros((0, 7)), np.random.default_rng(4))
    assert not np.allclose(transform, np.eye(4))
    cfg = stream_cfg["motion_net"]
    cells = window_cells(moved, t, scans, cfg, transform)
    n = len(scans[0][1].points)
    expected = odometry_cells(moved[:n], scans[0][1].pose, cfg["voxel_size"]) - odometry_anchor(scans[0][1].pose, cfg["voxel_size"])
    assert np.mean((cells[:n, :3] == expected).all(1)) > 0.999  # float32 rounding of the moved points aside
    plain = window_cells(points, t, scans, cfg)
    assert np.mean((cells[:n, :3] == plain[:n, :3]).all(1)) < 0.5  # it did move them


@pytest.mark.parametrize("name", ["tiny", "tiny-stream"])
def test_a_remembered_scan_joins_the_window_as_if_it_had_been_answered(sim_vlp16, name):
    """Segmenter.remember (the node's overloaded scans): the scans answered then see the window of
    a run that answered every scan, so the network gives the same output; skipping the scans
    instead leaves holes in the window, and the output changes (insmos::Segmenter::remember and
    test_motion_stream.cpp's C++ twin)."""
    model = _random_model(load_config(name), 11)
    seq = Sequence(sim_vlp16)
    every, remembering, skipping = (Segmenter(model, refine=False) for _ in range(3))
    compared = differ = 0
    for i in range(7):
        scan, pose, stamp = seq.scan(i), seq.pose(i), seq.time(i)
        a = every.process(scan, pose, stamp)
        if i % 3:
            assert np.array_equal(remembering.remember(scan, pose, stamp), a.valid)
            continue
        b, c = remembering.process(scan, pose, stamp), skipping.process(scan, pose, stamp)
        assert b.window_scans == a.window_scans
        assert np.array_equal(b.head_probability, a.head_probability), f"scan {i}"
        differ += not np.array_equal(c.head_probability, a.head_probability)
        compared += 1
    assert compared == 3 and differ == 2  # scan 0 has no past to miss
