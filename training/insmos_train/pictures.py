"""Bird's-eye-view pictures of a scan: points coloured static / moving, boxes coloured by moving state."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .data.boxes import CLASS_NAMES, box_corners_bev

STATIC_POINT, MOVING_POINT = "#9a9a9a", "#e0201b"
MISSED_POINT, FALSE_POINT = "#ff9d00", "#b04bff"
STATIC_BOX, MOVING_BOX = "#00c8d7", "#e0201b"


def bev_picture(path, xyz: np.ndarray, moving: np.ndarray, boxes: dict | None = None, title: str = "",
                extent: float = 40.0, truth: np.ndarray | None = None, dpi: int = 110) -> Path:
    """Writes a PNG (8 x 8 inches at ``dpi``). With ``truth`` (MOS classes of the points), points
    are coloured by outcome: true moving red, missed moving orange, false moving purple, static
    grey. A legend in the corner says so, so that the picture reads without the page's text."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xyz = np.asarray(xyz)
    moving = np.asarray(moving, bool)
    near = (np.abs(xyz[:, 0]) < extent) & (np.abs(xyz[:, 1]) < extent)
    fig, ax = plt.subplots(figsize=(8, 8), dpi=dpi)
    ax.set_facecolor("black")
    if truth is None:
        colours = np.where(moving, MOVING_POINT, STATIC_POINT)
    else:
        gt = np.asarray(truth) == 2
        colours = np.full(len(xyz), STATIC_POINT, dtype=object)
        colours[moving & gt] = MOVING_POINT
        colours[~moving & gt] = MISSED_POINT
        colours[moving & ~gt] = FALSE_POINT
    order = np.argsort(moving[near], kind="stable")  # moving points on top
    sel = np.flatnonzero(near)[order]
    ax.scatter(xyz[sel, 0], xyz[sel, 1], s=0.3 + 1.5 * moving[sel], c=list(colours[sel]), linewidths=0)
    if boxes is not None:
        for box, label, mov in zip(np.asarray(boxes["boxes"]).reshape(-1, 7), boxes["labels"], boxes["moving"]):
            corners = box_corners_bev(box)
            ring = np.vstack([corners, corners[:1]])
            colour = MOVING_BOX if mov else STATIC_BOX
            ax.plot(ring[:, 0], ring[:, 1], color=colour, linewidth=1.0)
            front = (corners[0] + corners[3]) / 2  # the box's +x side
            ax.plot([box[0], front[0]], [box[1], front[1]], color=colour, linewidth=0.6)
            if abs(box[0]) < extent and abs(box[1]) < extent:
                ax.text(box[0], box[1] + box[4] / 2 + 0.3, CLASS_NAMES[int(label)][0], color=colour, fontsize=5,
                        ha="center")
    from matplotlib.lines import Line2D

    keys = ([(MOVING_POINT, "moving, found"), (MISSED_POINT, "moving, missed"), (FALSE_POINT, "called moving, labelled static")]
            if truth is not None else [(MOVING_POINT, "called moving")]) + [(STATIC_POINT, "static")]
    handles = [Line2D([], [], marker="o", linestyle="", color=c, label=t) for c, t in keys]
    if boxes is not None:
        handles += [Line2D([], [], color=MOVING_BOX, label="moving box"), Line2D([], [], color=STATIC_BOX, label="static box")]
    ax.legend(handles=handles, loc="lower left", fontsize=6, facecolor="black", labelcolor="white", framealpha=0.7)
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent, extent)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=9)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
