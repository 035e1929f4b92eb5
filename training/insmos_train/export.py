"""Model artefacts: checkpoints, the exported ``NAME.json`` + ``NAME.safetensors`` (DESIGN §7), and the
parity fixtures for the C++ core.

Exported format (version 1):
* ``NAME.safetensors``: every tensor of the model's state dict in fp32 under its PyTorch name
  (``motion_net.stem.conv.weight`` …). Sparse conv weights are ``[kernel_volume, C_in, C_out]``,
  dense ones PyTorch's layouts. BatchNorm is *stored beside each conv* (``….bn.weight``,
  ``bias``, ``running_mean``, ``running_var``) and folded by the loader (the C++ core folds it at
  load time), so a reload in Python is exact.
* ``NAME.json``: ``format`` = "insmos-model", ``version``, the full ``config`` (architecture,
  voxel sizes, ranges, N, delta_t, classes, decoding and refinement defaults), ``bn_eps`` per
  module, ``tensors`` (name -> shape, the manifest the loaders check), ``safetensors`` (file name),
  and ``training`` (where and how it was trained).
"""
from __future__ import annotations

import datetime
import json
import platform
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from .detector import BN_EPS as DETECTOR_BN_EPS
from .network import InsMOS
from .motion_net import BN_EPS as MOTION_BN_EPS

FORMAT = "insmos-model"
VERSION = 1


# ---------------------------------------------------------------- checkpoints
def save_checkpoint(path, model: InsMOS, optimizer=None, scheduler=None, **info) -> None:
    state = dict(config=model.cfg, model=_unwrap(model).state_dict(), info=info)
    if optimizer is not None:
        state["optimizer"] = optimizer.state_dict()
    if scheduler is not None:
        state["scheduler"] = scheduler.state_dict()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(str(path) + ".tmp")
    torch.save(state, tmp)
    tmp.replace(path)  # never leave a half-written checkpoint behind


def load_checkpoint(path, map_location="cpu") -> dict:
    return torch.load(path, map_location=map_location, weights_only=False)


def _unwrap(model):
    return model.module if hasattr(model, "module") else model


# ---------------------------------------------------------------- exported model
def exported_tensors(model: InsMOS) -> dict[str, torch.Tensor]:
    return {name: t.detach().float().contiguous().cpu() for name, t in _unwrap(model).state_dict().items()
            if not name.endswith("num_batches_tracked")}


def portable_path(path, root=None) -> str:
    """A path as a model file records it (provenance): relative to ``root`` when it lies inside,
    else by name (its folder and file name), never one machine's absolute path."""
    p = Path(path).resolve()
    if root is not None:
        try:
            return p.relative_to(Path(root).resolve()).as_posix()
        except ValueError:
            pass
    return Path(p.parent.name, p.name).as_posix()


def export_model(model: InsMOS, out_json, training_info: dict | None = None) -> tuple[Path, Path]:
    out_json = Path(out_json)
    if out_json.suffix != ".json":
        out_json = out_json.with_suffix(".json")
    out_st = out_json.with_suffix(".safetensors")
    out_json.parent.mkdir(parents=True, exist_ok=True)
    tensors = exported_tensors(model)
    save_file(tensors, str(out_st), metadata={"format": FORMAT, "version": str(VERSION)})
    header = dict(
        format=FORMAT,
        version=VERSION,
        config=_unwrap(model).cfg,
        bn_eps=dict(motion_net=MOTION_BN_EPS, detector=DETECTOR_BN_EPS, fusion=DETECTOR_BN_EPS),
        bn_folded=False,
        safetensors=out_st.name,
        tensors={name: list(t.shape) for name, t in tensors.items()},
        training=dict(training_info or {}, exported=datetime.datetime.now().isoformat(timespec="seconds"),
                      torch=torch.__version__, host=platform.node()),
    )
    out_json.write_text(json.dumps(header, indent=1) + "\n")
    return out_json, out_st


def load_exported(json_path) -> InsMOS:
    json_path = Path(json_path)
    header = json.loads(json_path.read_text())
    if header.get("format") != FORMAT:
        raise ValueError(f"{json_path}: not an {FORMAT} file (format = {header.get('format')!r})")
    if header.get("version") != VERSION:
        raise ValueError(f"{json_path}: version {header.get('version')} (this code reads version {VERSION})")
    model = InsMOS(header["config"])
    tensors = load_file(str(json_path.parent / header["safetensors"]))
    expected = exported_tensors(model)
    for name, t in expected.items():
        if name not in tensors:
            raise ValueError(f"{json_path}: tensor {name!r} is missing")
        if tuple(tensors[name].shape) != tuple(t.shape):
            raise ValueError(f"{json_path}: tensor {name!r} has shape {tuple(tensors[name].shape)}, expected {tuple(t.shape)}")
    model.load_state_dict(tensors, strict=False)
    return model.eval()


def load_any(path, map_location="cpu") -> InsMOS:
    """A checkpoint (.pt) or an exported model (.json)."""
    path = Path(path)
    if path.suffix == ".json":
        return load_exported(path)
    state = load_checkpoint(path, map_location)
    model = InsMOS(state["config"])
    model.load_state_dict(state["model"])
    return model.eval()


# ---------------------------------------------------------------- parity fixtures
# Modules whose outputs are recorded (sparse outputs as coords + feats).
FIXTURE_MODULES = [
    "motion_net.stem", "motion_net.down.0", "motion_net.down.1", "motion_net.down.2",
    "motion_net.up.0", "motion_net.up.1", "motion_net.up.2", "motion_net.out",
    "detector.encoder.conv_input", "detector.encoder.conv1", "detector.encoder.conv2", "detector.encoder.conv3",
    "detector.encoder.conv4", "detector.encoder.conv_out", "detector.backbone", "detector.head",
    "fusion.inv_out", "fusion.fuse8", "fusion.fuse4", "fusion.fuse2", "fusion.fuse1", "fusion.up1",
    "fusion.refine", "fusion.final", "fusion.classifier",
]


def capture(model: InsMOS) -> tuple[dict, list]:
    """Forward hooks recording the FIXTURE_MODULES outputs of the next forward pass."""
    from .sparse import SparseTensor

    records: dict[str, torch.Tensor] = {}
    handles = []
    modules = dict(model.named_modules())

    def hook_for(name):
        def hook(_module, _inputs, output):
            outputs = output if isinstance(output, tuple) else (output,)
            for k, o in enumerate(outputs):
                key = name if len(outputs) == 1 else f"{name}.{k}"
                if isinstance(o, SparseTensor):
                    records[f"{key}.coords"] = o.coords[:, 1:].int().contiguous()
                    records[f"{key}.feats"] = o.feats.detach().float().contiguous()
                else:
                    records[key] = o.detach()[0].float().contiguous()
        return hook

    for name in FIXTURE_MODULES:
        if name in modules:
            handles.append(modules[name].register_forward_hook(hook_for(name)))
    return records, handles


def write_fixtures(model: InsMOS, sequence_dir, out_dir, last_scan: int, first_scan: int = 0) -> Path:
    """Runs the Python Segmenter over scans first_scan..last_scan of a sequence and records, for the
    last one, the window, every intermediate tensor and the outputs."""
    from .data.kitti import Sequence
    from .segmenter import Segmenter

    seq = Sequence(sequence_dir)
    segmenter = Segmenter(model, refine=True)
    for i in range(first_scan, last_scan):
        segmenter.process(seq.scan(i), seq.pose(i), seq.time(i))
    records, handles = capture(segmenter.model)
    captured = {}
    original_forward = segmenter.model.forward

    def forward_and_keep(batch):
        out = original_forward(batch)
        captured["batch"], captured["out"] = batch, out
        return out

    segmenter.model.forward = forward_and_keep
    try:
        result = segmenter.process(seq.scan(last_scan), seq.pose(last_scan), seq.time(last_scan))
    finally:
        segmenter.model.forward = original_forward
        for h in handles:
            h.remove()
    batch, out = captured["batch"], captured["out"]
    tensors = dict(records)
    tensors["input.coords4d"] = batch["coords4d"][:, 1:].int().contiguous()
    tensors["input.point_site4d"] = batch["point_site4d"].int().contiguous()
    tensors["input.points"] = batch["points"].float().contiguous()
    # clones: without the fusion module the final logits are the MotionNet tensor itself, and
    # safetensors refuses two names for one buffer
    tensors["motion.point_logits"] = out["motion_logits"].float().clone()
    if "det_input" in out:
        tensors["detector.input.coords"] = out["det_input"].coords[:, 1:].int().contiguous()
        tensors["detector.input.feats"] = out["det_input"].feats.float().contiguous()
        tensors["detector.point_voxel"] = out["point_voxel"].int().contiguous()
        tensors["detector.bev"] = out["bev"][0].float().contiguous()
    det = out["detections"][0]
    tensors["detector.boxes"] = torch.from_numpy(np.asarray(det["boxes"], np.float32).reshape(-1, 7).copy())
    tensors["detector.labels"] = torch.from_numpy(np.asarray(det["labels"], np.int32).copy())
    tensors["detector.scores"] = torch.from_numpy(np.asarray(det["scores"], np.float32).copy())
    tensors["output.logits"] = out["logits"].float().clone()
    tensors["output.valid"] = torch.from_numpy(result.valid.astype(np.uint8))
    tensors["output.network_moving"] = torch.from_numpy(result.network_moving.astype(np.uint8))
    tensors["output.probability"] = torch.from_numpy(result.probability.astype(np.float32))
    tensors["output.moving"] = torch.from_numpy(result.moving.astype(np.uint8))
    tensors["output.instance"] = torch.from_numpy(result.instance.astype(np.int32))
    tensors["output.box_moving"] = torch.from_numpy(np.asarray(result.boxes["moving"], np.uint8))
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(out_dir / "fixtures.safetensors"))
    (out_dir / "fixtures.json").write_text(json.dumps(dict(
        sequence=str(Path(sequence_dir).resolve()), first_scan=first_scan, last_scan=last_scan,
        tensors={k: dict(shape=list(v.shape), dtype=str(v.dtype).replace("torch.", "")) for k, v in sorted(tensors.items())},
        note="Intermediate tensors of the Python reference for scan last_scan after running scans "
             "first_scan..last_scan-1 (refinement history). Sparse tensors: NAME.coords (rows, x y z [t]) "
             "int32 in finest-grid units + NAME.feats; dense: the first sample's (C, H, W).",
    ), indent=1) + "\n")
    return out_dir
