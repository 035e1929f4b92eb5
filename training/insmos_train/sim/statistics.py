"""Sensor statistics of a sequence, to compare a real LiDAR with the simulator (``train.py simstats``).

Everything is measured from the points alone, the same way for real and simulated scans, so that
the two can be put side by side (docs/SIMULATOR.md, "Real against simulated"):

* **Rings.** A spinning LiDAR's file is written ring by ring, each ring in azimuth order (KITTI's
  scans and the simulator's alike). A ring ends where the azimuth wraps around (+pi -> -pi in the
  direction of rotation); KITTI's rings start a few columns before the wrap and flicker across it,
  so a wrap back the other way cancels a wrap (a ring is never split into a few stray points).
* **Columns and return rate.** A ring's column count is 2 pi over the median azimuth step between
  its neighbouring points (random dropouts do not move the median); its return rate is points over
  columns. Rings are pooled by elevation (the median elevation of their points).
* **Interior dropouts by range.** Between two neighbours of a ring with about the same range
  (no depth edge, no sky), every column skipped is a ray that hit that surface and gave no return:
  missing / (missing + returned) in range bins.
* **Range noise by range.** On three consecutive columns of a smooth surface the second difference
  of the range is noise (flat ground at a fixed elevation has a constant range; a wall's curvature is
  far below a millimetre per column): sigma = 1.4826 * MAD / sqrt(6).
* **Ground roughness.** Planes fitted in 1 m bird's-eye cells to the points well below the sensor;
  the RMS residual of the near-level cells, by range.
* **Intensity** histogram and mean intensity by range; **range** histogram; with ``labels/``,
  **interior dropout by class** and **car points by distance** (points per car instance, by the
  distance of its centroid). KITTI's ``labels/`` cover scans 0-2 only.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..data import kitti

RANGE_EDGES = np.array([0, 5, 10, 15, 20, 30, 40, 50, 60, 80, 120, 250], np.float64)
ELEVATION_STEP = 1.0  # degrees: bins of the return rate by elevation
ELEVATION_EDGES = np.arange(-30.0, 30.0 + ELEVATION_STEP, ELEVATION_STEP)
INTENSITY_EDGES = np.linspace(0.0, 1.0, 41)
CAR_DISTANCE_EDGES = np.array([0, 10, 20, 30, 40, 60, 80], np.float64)
GROUND_CELL = 1.0  # metres
GROUND_BELOW = 1.2  # points this far below the sensor or more are ground candidates
GROUND_MIN_POINTS = 6
GROUND_MIN_SPREAD = 0.15  # metres: the smaller standard deviation of a cell's points across the plane
GROUND_MAX_SLOPE = 0.15  # cells steeper than this (curbs, car sides) are not counted as ground
MAX_DROP_GAP = 5  # a larger gap between neighbours is an absence (window, cut-out), not a dropout
SMOOTH_RANGE = (0.05, 0.1)  # neighbours within max(0.1 m, 5 % of the range) lie on one surface
NOISE_MAX_SECOND_DIFF = 0.5  # metres: larger second differences are edges, not noise
CAR_IDS = (10, 252)
MIN_SAMPLES = 500  # second differences a range bin needs for a noise figure
MIN_CELLS = 20  # ground cells a range bin needs for a roughness figure
CLASSES = 1 << 16  # semantic ids are 16 bits
# Interior dropout by class (with labels/): SemanticKITTI ids pooled under a name.
DROP_CLASSES = {"car": (10, 252), "road": (40,), "sidewalk": (48,), "building": (50,), "vegetation": (70,)}


def ring_index(points: np.ndarray) -> np.ndarray:
    """Ring of every point (0 = the file's first ring), from the azimuth wraps."""
    az = np.arctan2(points[:, 1], points[:, 0])
    if len(az) < 2:
        return np.zeros(len(az), np.int64)
    d = np.diff(az)
    direction = 1.0 if np.median(d) >= 0 else -1.0
    d = d * direction
    wraps = (d < -math.pi).astype(np.int64) - (d > math.pi).astype(np.int64)
    ring = np.concatenate([[0], np.cumsum(wraps)])
    return ring - ring.min()


class Accumulator:
    """Sums over scans; ``finish`` turns them into the statistics."""

    def __init__(self):
        nr, ne = len(RANGE_EDGES) - 1, len(ELEVATION_EDGES) - 1
        self.scans = 0
        self.points_per_scan: list[int] = []
        self.rings_per_scan: list[int] = []
        self.ring_elevation: list[float] = []
        self.ring_rate: list[float] = []
        self.ring_columns: list[float] = []
        self.rate_sum, self.rate_n = np.zeros(ne), np.zeros(ne)
        self.missing, self.returned = np.zeros(nr), np.zeros(nr)
        self.second_diff: list[list[np.ndarray]] = [[] for _ in range(nr)]
        self.ground_second_diff: list[list[np.ndarray]] = [[] for _ in range(nr)]  # points below the sensor
        self.ground_rms: list[list[np.ndarray]] = [[] for _ in range(nr)]
        self.intensity_hist = np.zeros(len(INTENSITY_EDGES) - 1)
        self.intensity_sum, self.range_hist = np.zeros(nr), np.zeros(nr)
        self.car_points: list[list[int]] = [[] for _ in range(len(CAR_DISTANCE_EDGES) - 1)]
        self.labelled_scans = 0
        self.class_missing, self.class_returned = np.zeros(CLASSES), np.zeros(CLASSES)

    # ---------------------------------------------------------------- one scan
    def add(self, points: np.ndarray, semantic: np.ndarray | None = None, instance: np.ndarray | None = None):
        points = np.asarray(points, np.float64)
        xyz, intensity = points[:, :3], points[:, 3]
        r = np.linalg.norm(xyz, axis=1)
        ok = r > 1e-6
        self.scans += 1
        self.points_per_scan.append(int(len(points)))
        rbin = np.clip(np.searchsorted(RANGE_EDGES, r, side="right") - 1, 0, len(RANGE_EDGES) - 2)
        self.range_hist += np.bincount(rbin, minlength=len(RANGE_EDGES) - 1)
        self.intensity_sum += np.bincount(rbin, weights=intensity, minlength=len(RANGE_EDGES) - 1)
        self.intensity_hist += np.histogram(np.clip(intensity, 0.0, 1.0), INTENSITY_EDGES)[0]
        elevation = np.degrees(np.arcsin(np.clip(xyz[:, 2] / np.where(ok, r, 1.0), -1.0, 1.0)))
        az = np.arctan2(xyz[:, 1], xyz[:, 0])
        ring = ring_index(points)
        self._rings(ring, az, r, elevation, rbin, xyz[:, 2] < -GROUND_BELOW, semantic)
        self._ground(xyz, r)
        if semantic is not None and instance is not None:
            self._cars(xyz, semantic, instance)

    def _rings(self, ring, az, r, elevation, rbin, low, semantic):
        starts = np.flatnonzero(np.diff(np.concatenate([[-1], ring])))  # ring runs in file order
        bounds = np.append(starts, len(ring))
        self.rings_per_scan.append(len(starts))
        for a, b in zip(bounds[:-1], bounds[1:]):
            if b - a < 3:
                continue
            step = (np.diff(az[a:b]) + math.pi) % (2 * math.pi) - math.pi
            step = np.abs(step)
            small = step[(step > 1e-5) & (step < 0.02)]
            if len(small) < 3:
                continue
            unit = float(np.median(small))
            columns = 2 * math.pi / unit
            el = float(np.median(elevation[a:b]))
            rate = (b - a) / columns
            self.ring_elevation.append(el)
            self.ring_rate.append(rate)
            self.ring_columns.append(columns)
            e = np.searchsorted(ELEVATION_EDGES, el, side="right") - 1
            if 0 <= e < len(self.rate_sum):
                self.rate_sum[e] += min(rate, 1.0)
                self.rate_n[e] += 1
            # Interior dropouts: columns skipped between neighbours on one surface.
            gap = np.rint(step / unit).astype(np.int64) - 1
            r0, r1 = r[a:b - 1], r[a + 1:b]
            same = np.abs(r1 - r0) < np.maximum(SMOOTH_RANGE[1], SMOOTH_RANGE[0] * np.minimum(r0, r1))
            counted = same & (gap >= 0) & (gap <= MAX_DROP_GAP)
            mid_bin = np.clip(np.searchsorted(RANGE_EDGES, 0.5 * (r0 + r1), side="right") - 1, 0,
                              len(RANGE_EDGES) - 2)
            self.missing += np.bincount(mid_bin[counted], weights=gap[counted], minlength=len(self.missing))
            self.returned += np.bincount(mid_bin[counted], minlength=len(self.returned))
            if semantic is not None:  # by class, where both neighbours are of the same class
                sem = semantic[a:b].astype(np.int64)
                one = counted & (sem[:-1] == sem[1:])
                self.class_missing += np.bincount(sem[1:][one], weights=gap[one], minlength=CLASSES)
                self.class_returned += np.bincount(sem[1:][one], minlength=CLASSES)
            # Range noise: second differences over three consecutive columns of one surface.
            consecutive = (gap == 0) & same
            both = consecutive[:-1] & consecutive[1:]
            rr = r[a:b]
            dd = rr[:-2] - 2 * rr[1:-1] + rr[2:]
            keep = both & (np.abs(dd) < NOISE_MAX_SECOND_DIFF)
            centre_bin = rbin[a + 1:b - 1]
            on_ground = keep & low[a + 1:b - 1]
            for k in np.unique(centre_bin[keep]):
                self.second_diff[k].append(dd[keep & (centre_bin == k)].astype(np.float32))
                self.ground_second_diff[k].append(dd[on_ground & (centre_bin == k)].astype(np.float32))

    def _ground(self, xyz, r):
        rho = np.hypot(xyz[:, 0], xyz[:, 1])
        cand = (xyz[:, 2] < -GROUND_BELOW) & (rho > 3.0) & (rho < RANGE_EDGES[-2])
        if cand.sum() < GROUND_MIN_POINTS:
            return
        p = xyz[cand]
        cell = np.floor(p[:, :2] / GROUND_CELL).astype(np.int64)
        key = (cell[:, 0] + 100_000) * 200_003 + (cell[:, 1] + 100_000)
        uniq, inv = np.unique(key, return_inverse=True)
        centre = (np.stack([uniq // 200_003, uniq % 200_003], axis=1) - 100_000 + 0.5) * GROUND_CELL
        u = np.column_stack([p[:, 0] - centre[inv, 0], p[:, 1] - centre[inv, 1], np.ones(len(p))])
        z = p[:, 2]
        m = len(uniq)
        A = np.zeros((m, 3, 3))
        b = np.zeros((m, 3))
        for i in range(3):
            b[:, i] = np.bincount(inv, weights=u[:, i] * z, minlength=m)
            for j in range(i, 3):
                A[:, i, j] = A[:, j, i] = np.bincount(inv, weights=u[:, i] * u[:, j], minlength=m)
        zz = np.bincount(inv, weights=z * z, minlength=m)
        n = A[:, 2, 2]
        # A plane needs points spread both ways: far away, a cell holds a single ring's arc (a line).
        mean_xy = np.stack([A[:, 0, 2], A[:, 1, 2]], axis=1) / np.maximum(n, 1)[:, None]
        cov = A[:, :2, :2] / np.maximum(n, 1)[:, None, None] - mean_xy[:, :, None] * mean_xy[:, None, :]
        spread = np.linalg.eigvalsh(cov)[:, 0]
        fit = (n >= GROUND_MIN_POINTS) & (spread > GROUND_MIN_SPREAD ** 2)
        if not fit.any():
            return
        beta = np.linalg.solve(A[fit], b[fit][..., None])[..., 0]
        ss = np.maximum(zz[fit] - np.einsum("ij,ij->i", beta, b[fit]), 0.0)
        rms = np.sqrt(ss / n[fit])
        level = np.hypot(beta[:, 0], beta[:, 1]) < GROUND_MAX_SLOPE
        dist = np.hypot(centre[fit, 0], centre[fit, 1])
        k = np.clip(np.searchsorted(RANGE_EDGES, dist, side="right") - 1, 0, len(RANGE_EDGES) - 2)
        for kk in np.unique(k[level]):
            self.ground_rms[kk].append(rms[level & (k == kk)].astype(np.float32))

    def _cars(self, xyz, semantic, instance):
        self.labelled_scans += 1
        car = np.isin(semantic, CAR_IDS) & (instance > 0)
        for inst in np.unique(instance[car]):
            members = car & (instance == inst)
            dist = float(np.hypot(*xyz[members, :2].mean(axis=0)))
            k = np.searchsorted(CAR_DISTANCE_EDGES, dist, side="right") - 1
            if 0 <= k < len(self.car_points):
                self.car_points[k].append(int(members.sum()))

    # ---------------------------------------------------------------- the statistics
    def finish(self) -> dict:
        if not self.scans:
            raise ValueError("no scans were measured")
        pps = np.asarray(self.points_per_scan)
        with np.errstate(invalid="ignore", divide="ignore"):
            rate = self.rate_sum / self.rate_n
            drop = self.missing / (self.missing + self.returned)
            mean_intensity = self.intensity_sum / self.range_hist
        noise = [_robust_sigma(np.concatenate(x)) / math.sqrt(6) if x else None for x in self.second_diff]
        ground_noise = [_robust_sigma(np.concatenate(x)) / math.sqrt(6) if sum(map(len, x)) >= MIN_SAMPLES else None
                        for x in self.ground_second_diff]
        ground = [float(np.median(np.concatenate(x))) if sum(map(len, x)) >= MIN_CELLS else None
                  for x in self.ground_rms]
        all_dd = [d for x in self.second_diff for d in x]
        all_ground = [g for x in self.ground_rms for g in x]
        el, rr, cols = (np.asarray(a) for a in (self.ring_elevation, self.ring_rate, self.ring_columns))
        return {
            "scans": self.scans,
            "points_per_scan": {"mean": float(pps.mean()), "min": int(pps.min()), "max": int(pps.max()),
                                "all": pps.tolist()},
            "rings_per_scan": float(np.median(self.rings_per_scan)),
            "columns": float(np.median(cols)) if len(cols) else None,
            "return_rate": float(np.clip(rr, 0, 1).mean()) if len(rr) else None,
            "return_rate_upper": _mean_where(rr, el > -8.5),
            "return_rate_lower": _mean_where(rr, el <= -8.5),
            "return_rate_by_elevation": _series(ELEVATION_EDGES, rate),
            "interior_drop": float(self.missing.sum() / max(self.missing.sum() + self.returned.sum(), 1)),
            "interior_drop_by_range": _series(RANGE_EDGES, drop),
            "range_noise": _robust_sigma(np.concatenate(all_dd)) / math.sqrt(6) if all_dd else None,
            "range_noise_by_range": _series(RANGE_EDGES, np.array([np.nan if v is None else v for v in noise])),
            "ground_range_noise_by_range": _series(RANGE_EDGES, np.array([np.nan if v is None else v
                                                                          for v in ground_noise])),
            "ground_roughness": float(np.median(np.concatenate(all_ground))) if all_ground else None,
            "ground_roughness_by_range": _series(RANGE_EDGES, np.array([np.nan if v is None else v for v in ground])),
            "intensity_histogram": {"edges": INTENSITY_EDGES.tolist(),
                                    "share": (self.intensity_hist / max(self.intensity_hist.sum(), 1)).tolist()},
            "intensity_quantiles": _hist_quantiles(self.intensity_hist, INTENSITY_EDGES, (0.1, 0.5, 0.9)),
            "intensity_by_range": _series(RANGE_EDGES, mean_intensity),
            "range_share": _series(RANGE_EDGES, self.range_hist / max(self.range_hist.sum(), 1)),
            "labelled_scans": self.labelled_scans,
            "interior_drop_by_class": {name: _rate(self.class_missing[list(ids)].sum(),
                                                   self.class_returned[list(ids)].sum())
                                       for name, ids in DROP_CLASSES.items()},
            "car_points_by_distance": _series(CAR_DISTANCE_EDGES, np.array(
                [float(np.median(c)) if c else np.nan for c in self.car_points])),
        }


def _rate(missing, returned, least: int = 1000):
    return float(missing / (missing + returned)) if returned >= least else None


def _robust_sigma(x: np.ndarray) -> float:
    return float(1.4826 * np.median(np.abs(x - np.median(x)))) if len(x) else float("nan")


def _mean_where(values, mask):
    return float(np.clip(values[mask], 0, 1).mean()) if mask.any() else None


def _series(edges, values) -> dict:
    """{"lo", "hi", "value"} with NaN as None (JSON)."""
    return {"lo": np.asarray(edges[:-1]).tolist(), "hi": np.asarray(edges[1:]).tolist(),
            "value": [None if not np.isfinite(v) else float(v) for v in np.asarray(values, np.float64)]}


def _hist_quantiles(hist, edges, qs) -> list:
    cdf = np.cumsum(hist) / max(hist.sum(), 1)
    return [float(np.interp(q, np.concatenate([[0], cdf]), edges)) for q in qs]


def sequence_statistics(seq_dirs, every: int = 1, max_scans: int | None = None) -> dict:
    """Statistics pooled over one or more sequence folders (every ``every``-th scan)."""
    acc = Accumulator()
    names = []
    for seq_dir in [seq_dirs] if isinstance(seq_dirs, (str, Path)) else seq_dirs:
        seq = kitti.Sequence(seq_dir)
        names.append(str(seq.dir))
        picked = list(range(0, len(seq), max(every, 1)))[:max_scans]
        for i in picked:
            labelled = seq.has_labels(i)
            semantic, instance = seq.labels(i) if labelled else (None, None)
            points = seq.scan(i)
            if semantic is not None and len(semantic) != len(points):
                raise ValueError(f"{seq.dir}/labels/{seq.frames[i]}.label: {len(semantic)} labels for "
                                 f"{len(points)} points")
            acc.add(points, semantic, instance)
    stats = acc.finish()
    stats["sequences"] = names
    return stats


# ---------------------------------------------------------------- comparison: table and pictures
TABLE_ROWS = (
    ("points a scan (mean)", lambda s: s["points_per_scan"]["mean"], "{:,.0f}"),
    ("rings found a scan", lambda s: s["rings_per_scan"], "{:.0f}"),
    ("columns a ring (median)", lambda s: s["columns"], "{:.0f}"),
    ("return rate, rings above -8.5°", lambda s: s["return_rate_upper"], "{:.3f}"),
    ("return rate, rings below -8.5°", lambda s: s["return_rate_lower"], "{:.3f}"),
    ("interior dropout (all ranges)", lambda s: s["interior_drop"], "{:.4f}"),
    ("interior dropout 0–10 m", lambda s: pooled(s["interior_drop_by_range"], 0, 10), "{:.4f}"),
    ("interior dropout 20–50 m", lambda s: pooled(s["interior_drop_by_range"], 20, 50), "{:.4f}"),
    ("interior dropout on cars (labels)", lambda s: s["interior_drop_by_class"]["car"], "{:.4f}"),
    ("interior dropout on the road (labels)", lambda s: s["interior_drop_by_class"]["road"], "{:.4f}"),
    ("interior dropout on buildings (labels)", lambda s: s["interior_drop_by_class"]["building"], "{:.4f}"),
    ("range noise σ (m)", lambda s: s["range_noise"], "{:.4f}"),
    ("range noise σ 30–60 m (m)", lambda s: pooled(s["range_noise_by_range"], 30, 60), "{:.4f}"),
    ("range noise σ on the ground 5–20 m (m)", lambda s: pooled(s["ground_range_noise_by_range"], 5, 20), "{:.4f}"),
    ("range noise σ on the ground 20–40 m (m)", lambda s: pooled(s["ground_range_noise_by_range"], 20, 40), "{:.4f}"),
    ("ground roughness, RMS in 1 m cells (m)", lambda s: s["ground_roughness"], "{:.4f}"),
    ("intensity 10 / 50 / 90 %", lambda s: s["intensity_quantiles"], "{:.2f} / {:.2f} / {:.2f}"),
    ("points on a car 10–20 m / 20–30 m away (median, labels)",
     lambda s: [_value_at(s["car_points_by_distance"], lo) for lo in (10, 20)], "{} / {}"),
    ("points within 10 m", lambda s: _share(s, 0, 10), "{:.1%}"),
    ("points beyond 30 m", lambda s: _share(s, 30, 1e9), "{:.1%}"),
)


def pooled(series, lo, hi):
    vals = [v for a, b, v in zip(series["lo"], series["hi"], series["value"]) if a >= lo and b <= hi and v is not None]
    return float(np.mean(vals)) if vals else None


def _value_at(series, lo):
    for a, v in zip(series["lo"], series["value"]):
        if a == lo:
            return "–" if v is None else f"{v:.0f}"
    return "–"


def _share(stats, lo, hi):
    s = stats["range_share"]
    return float(sum(v or 0.0 for a, b, v in zip(s["lo"], s["hi"], s["value"]) if a >= lo and b <= hi))


def _fmt(value, pattern):
    if value is None:
        return "–"
    if isinstance(value, (list, tuple)):
        return pattern.format(*value)
    return pattern.format(value)


def _get(getter, stats):
    try:
        return getter(stats)
    except KeyError:  # a statistics file written before this statistic existed
        return None


def comparison_table(columns: list[tuple[str, dict]]) -> str:
    """Markdown table: one row per statistic, one column per (label, stats)."""
    lines = ["| statistic | " + " | ".join(label for label, _ in columns) + " |",
             "|---|" + "---|" * len(columns)]
    for name, get, pattern in TABLE_ROWS:
        lines.append(f"| {name} | " + " | ".join(_fmt(_get(get, s), pattern) for _, s in columns) + " |")
    return "\n".join(lines) + "\n"


def comparison_figure(path, columns: list[tuple[str, dict]]) -> Path:
    """One small PNG with the profiles side by side (return rate by elevation, dropout, noise and
    roughness by range, intensity histogram)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(12, 6.5), dpi=72)
    panels = (
        ("return_rate_by_elevation", "return rate by elevation", "elevation (°)", "returns / columns"),
        ("interior_drop_by_range", "interior dropout by range", "range (m)", "missing / rays"),
        ("ground_range_noise_by_range", "range noise on the ground by range", "range (m)", "σ (m)"),
        ("ground_roughness_by_range", "ground roughness by range", "range (m)", "RMS in 1 m cells (m)"),
        ("intensity_histogram", "intensity", "intensity", "share of points"),
        ("range_share", "points by range", "range (m)", "share of points"),
    )
    for ax, (key, title, xlabel, ylabel) in zip(axes.ravel(), panels):
        for label, s in columns:
            if key not in s:
                continue
            series = s[key]
            if key == "intensity_histogram":
                e = np.asarray(series["edges"])
                x, y = 0.5 * (e[:-1] + e[1:]), np.asarray(series["share"])
            else:
                x = 0.5 * (np.asarray(series["lo"]) + np.asarray(series["hi"]))
                y = np.array([np.nan if v is None else v for v in series["value"]])
            ax.plot(x, y, marker=".", label=label)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(xlabel, fontsize=8)
        ax.set_ylabel(ylabel, fontsize=8)
        ax.tick_params(labelsize=7)
        if key in ("interior_drop_by_range", "ground_range_noise_by_range", "range_share"):
            ax.set_xlim(0, 80)
        if key == "ground_roughness_by_range":
            ax.set_xlim(0, 50)
        if key == "return_rate_by_elevation":
            ax.set_xlim(-26, 4)
    axes[0, 0].legend(fontsize=7)
    return _save(fig, path)


def write_comparison(out_dir, columns: list[tuple[str, dict]]) -> dict:
    """OUT/stats_<label>.json for every column, OUT/comparison.md and OUT/comparison.png."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = {}
    for label, stats in columns:
        p = out / f"stats_{_slug(label)}.json"
        p.write_text(json.dumps(stats, indent=1) + "\n")
        written[label] = p
    (out / "comparison.md").write_text(comparison_table(columns))
    comparison_figure(out / "comparison.png", columns)
    return written


def _slug(label: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in label)


# ---------------------------------------------------------------- the car's own shadow
SHADOW_BINS = 120  # 3 degree azimuth bins
SHADOW_BLOCKED = 0.5  # a ring returning less than half its rays in a bin is blocked there
PARTIAL_RING = 0.4  # rings with fewer returns than this share of their columns are cut by the file's start


def blocked_beams(seq_dirs, bins: int = SHADOW_BINS, every: int = 1, max_scans: int | None = None) -> np.ndarray:
    """How many of the lowest rings the vehicle itself blocks in each azimuth bin (-180° .. 180°).

    From the bottom ring up, a ring is blocked in a bin where it returns less than half of its rays
    over all the scans; counting stops at the first ring that is not. Rings cut by the start of the
    file (KITTI's first and last, a few hundred points) are left out. This is the mask a profile's
    ``blocked_beams`` holds (KITTI's car: sensors.py).
    """
    counts, scans, columns = None, 0, []
    for seq_dir in [seq_dirs] if isinstance(seq_dirs, (str, Path)) else seq_dirs:
        seq = kitti.Sequence(seq_dir)
        for i in list(range(0, len(seq), max(every, 1)))[:max_scans]:
            points = seq.scan(i).astype(np.float64)
            ring = ring_index(points)
            az = np.arctan2(points[:, 1], points[:, 0])
            per_ring = np.bincount(ring)
            full = np.flatnonzero(per_ring >= PARTIAL_RING * np.median(per_ring[per_ring > 0]) * 1.0)
            # rings numbered from the bottom (the last full ring in the file is the lowest)
            rank = np.full(len(per_ring), -1)
            rank[full[::-1]] = np.arange(len(full))
            col = np.clip(((az + math.pi) / (2 * math.pi) * bins).astype(np.int64), 0, bins - 1)
            keep = rank[ring] >= 0
            grid = np.zeros((len(full), bins))
            np.add.at(grid, (rank[ring[keep]], col[keep]), 1.0)
            if counts is None:
                counts = grid
            else:
                n = min(len(counts), len(grid))
                counts = counts[:n] + grid[:n]
            step = np.abs((np.diff(az) + math.pi) % (2 * math.pi) - math.pi)
            columns.append(2 * math.pi / np.median(step[(step > 1e-5) & (step < 0.02)]))
            scans += 1
    if counts is None:
        raise ValueError("no scans were measured")
    rate = counts / (scans * np.median(columns) / bins)
    blocked = np.zeros(bins, np.int64)
    for b in range(bins):
        while blocked[b] < len(rate) and rate[blocked[b], b] < SHADOW_BLOCKED:
            blocked[b] += 1
    return blocked


def shadow_figure(path, columns: list[tuple[str, np.ndarray]]) -> Path:
    """PNG of blocked_beams by azimuth for every (label, blocked beams)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 2.6), dpi=72)
    for label, blocked in columns:
        bins = len(blocked)
        centre = -180 + (np.arange(bins) + 0.5) * 360 / bins
        ax.step(centre, blocked, where="mid", label=label)
    ax.set_xlabel("azimuth (°; 0 = ahead, 90 = left)", fontsize=8)
    ax.set_ylabel("lowest rings blocked", fontsize=8)
    ax.set_xlim(-180, 180)
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=7)
    return _save(fig, path)


def _save(fig, path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
