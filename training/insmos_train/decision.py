"""How per-point logits become moving labels (docs/TRAINING.md, "Calibration"), mirrored by ``src/core/decision.cpp``.

The paper labels a point moving where the moving logit is the largest (``argmax``). A model
trained with a moving-class weight w calls a point moving by argmax once its true moving
posterior exceeds about 1/(1+w): with the ``lite`` weight 5 that is 1/6, so argmax trades a lot
of precision for recall. ``train.py calibrate`` therefore picks, on the validation sequences, a
``threshold`` rule instead:

    p = (1 - motion_head_weight) * softmax(logits)[moving] + motion_head_weight * softmax(motion_logits)[moving]
    moving  <=>  p > moving_threshold

``motion_head_weight`` mixes in MotionNet's own head (a two-head average). The refinement's
``beta0`` is compared with the same p. A model without a ``decision`` section uses ``argmax``.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

RULES = ("argmax", "threshold")


@dataclass(frozen=True)
class Decision:
    rule: str = "argmax"
    moving_threshold: float = 0.5
    motion_head_weight: float = 0.0

    def __post_init__(self):
        if self.rule not in RULES:
            raise ValueError(f"decision.rule must be one of {RULES}, got {self.rule!r}")
        if not 0.0 <= self.moving_threshold < 1.0:
            raise ValueError(f"decision.moving_threshold must be in [0, 1), got {self.moving_threshold}")
        if not 0.0 <= self.motion_head_weight <= 1.0:
            raise ValueError(f"decision.motion_head_weight must be in [0, 1], got {self.motion_head_weight}")
        if self.rule == "argmax" and self.motion_head_weight != 0.0:
            raise ValueError("decision.motion_head_weight needs rule 'threshold' (argmax reads the final head only)")

    @classmethod
    def from_cfg(cls, cfg: dict | None) -> "Decision":
        return cls(**(cfg or {}))

    def to_cfg(self) -> dict:
        return asdict(self)

    def probability(self, logits: torch.Tensor, motion_logits: torch.Tensor) -> torch.Tensor:
        """(P,) float32 moving probability: the final head's, or the two heads' weighted mean."""
        if self.motion_head_weight == 0.0:
            return head_probability(logits)
        return self.mix(head_probability(logits), head_probability(motion_logits))

    def mix(self, p_final: torch.Tensor, p_motion: torch.Tensor) -> torch.Tensor:
        """The decision's probability from the two heads' moving probabilities (float32)."""
        if self.motion_head_weight == 0.0:
            return p_final
        w = torch.tensor(self.motion_head_weight, dtype=torch.float32)
        return (1 - w) * p_final + w * p_motion

    def label(self, logits: torch.Tensor, motion_logits: torch.Tensor) -> torch.Tensor:
        """(P,) bool moving labels."""
        return self.label_of(logits, self.probability(logits, motion_logits))

    def label_of(self, logits: torch.Tensor, probability: torch.Tensor) -> torch.Tensor:
        """(P,) bool moving labels given the decision's probability (argmax reads the logits)."""
        if self.rule == "argmax":
            return argmax_moving(logits)
        return probability > self.moving_threshold


def head_probability(logits: torch.Tensor) -> torch.Tensor:
    """softmax(logits)[:, moving] of one head, in float32."""
    return torch.softmax(logits.float(), dim=1)[:, 2]


def argmax_moving(logits: torch.Tensor) -> torch.Tensor:
    """Moving where the moving logit is the largest (ties: the first class wins, so 0,0,0 is static)."""
    return torch.argmax(logits, dim=1) == 2
