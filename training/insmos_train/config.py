"""Model and training configurations: JSON files in training/configs/, with inheritance and overrides.

A config file may name a ``"base"`` config; its own keys are merged over the base recursively.
Command-line overrides are ``dotted.key=value`` strings whose value is parsed as JSON when it can
be (``train.epochs=3``, ``fusion.instance_levels=[1]``) and kept as a string otherwise.
"""
from __future__ import annotations

import copy
import json
from pathlib import Path

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


def config_path(name_or_path) -> Path:
    path = Path(name_or_path)
    if path.suffix == ".json" and path.exists():
        return path
    candidate = CONFIG_DIR / f"{name_or_path}.json"
    if candidate.exists():
        return candidate
    known = ", ".join(sorted(p.stem for p in CONFIG_DIR.glob("*.json")))
    raise FileNotFoundError(f"no config {name_or_path!r} (a .json path, or one of: {known})")


def load_config(name_or_path, overrides=()) -> dict:
    path = config_path(name_or_path)
    cfg = json.loads(path.read_text())
    base = cfg.pop("base", None)
    if base is not None:
        cfg = merge(load_config(base), cfg)
    for item in overrides:
        apply_override(cfg, item)
    return cfg


def merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def apply_override(cfg: dict, item: str) -> None:
    if "=" not in item:
        raise ValueError(f"override {item!r} is not key=value")
    key, raw = item.split("=", 1)
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    node = cfg
    parts = key.split(".")
    for part in parts[:-1]:
        if not isinstance(node.get(part), dict):
            raise KeyError(f"override {item!r}: {part!r} is not a config section")
        node = node[part]
    if parts[-1] not in node:
        raise KeyError(f"override {item!r}: unknown key {parts[-1]!r} (known: {', '.join(node)})")
    node[parts[-1]] = value
