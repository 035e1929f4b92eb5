"""Sensor statistics (train.py simstats) and the sensor profiles they were used to check."""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from insmos_train.cli import main
from insmos_train.data import kitti
from insmos_train.sim import statistics
from insmos_train.sim.sensors import ALIASES, PROFILES, get_profile
from insmos_train.sim.simulate import SENSORS, simulate_sequence

REAL = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "semantickitti_seq00_0-39" / "sequences" / "00"


def _ground_rings(elevations_deg, columns, noise, drop, rng, height=1.73):
    """A ring-by-ring scan of flat ground (each ring counter-clockwise from behind the sensor), range
    noise ``noise`` and random dropouts ``drop``: what the statistics must measure back."""
    rings = []
    az = -math.pi + (np.arange(columns) + 0.5) * 2 * math.pi / columns
    for el in np.radians(elevations_deg):
        r = height / math.sin(-el) + rng.normal(0.0, noise, columns)
        keep = rng.random(columns) >= drop
        xyz = np.column_stack([r * math.cos(el) * np.cos(az), r * math.cos(el) * np.sin(az), r * math.sin(el)])
        rings.append(np.column_stack([xyz, np.full(columns, 0.3)])[keep])
    return [len(x) for x in rings], np.concatenate(rings).astype(np.float32)


def test_statistics_measure_a_known_scan():
    rng = np.random.default_rng(0)
    counts, points = _ground_rings(np.linspace(-8, -20, 12), 2000, noise=0.01, drop=0.1, rng=rng)
    ring = statistics.ring_index(points)
    assert np.bincount(ring).tolist() == counts
    acc = statistics.Accumulator()
    acc.add(points)
    s = acc.finish()
    assert s["rings_per_scan"] == 12
    assert s["columns"] == pytest.approx(2000, rel=0.01)
    assert s["return_rate"] == pytest.approx(0.9, abs=0.01)
    assert s["interior_drop"] == pytest.approx(0.1, abs=0.015)
    assert s["range_noise"] == pytest.approx(0.01, rel=0.1)
    assert s["intensity_quantiles"][1] == pytest.approx(0.3, abs=0.03)


def test_blocked_beams_finds_a_shadow(tmp_path):
    rng = np.random.default_rng(1)
    _, points = _ground_rings(np.linspace(-8, -20, 12), 1800, noise=0.005, drop=0.0, rng=rng)
    # The lowest 3 rings see nothing behind the sensor (|azimuth| > 160 deg).
    el = np.degrees(np.arcsin(points[:, 2] / np.linalg.norm(points[:, :3], axis=1)))
    az = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
    kept = points[~((el < -17.5) & (np.abs(az) > 160.0))]
    kitti.write_scan(tmp_path / "sequences" / "00" / "velodyne" / "000000.bin", kept)
    blocked = statistics.blocked_beams(tmp_path / "sequences" / "00", bins=36)
    assert blocked[0] == 3 and blocked[-1] == 3
    assert (blocked[2:-2] == 0).all()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """Two vlp16 scans, and the same with ten times the random dropout."""
    root = tmp_path_factory.mktemp("simstats")
    base = simulate_sequence(root / "base", scans=2, seed=4, sensor="vlp16", scenario="parking", progress=False)
    lossy = dataclasses.replace(PROFILES["vlp16"], name="vlp16-lossy", dropout=0.2)
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(PROFILES, "vlp16-lossy", lossy)
        worse = simulate_sequence(root / "lossy", scans=2, seed=4, sensor="vlp16-lossy", scenario="parking",
                                  progress=False)
    return base, worse


def test_rings_of_a_simulated_scan_sum_to_the_scan(tiny):
    base, _ = tiny
    points = kitti.read_scan(base / "velodyne" / "000000.bin")
    ring = statistics.ring_index(points)
    counts = np.bincount(ring)
    assert counts.sum() == len(points)
    assert len(counts) == 16
    elevation = np.degrees(np.arcsin(points[:, 2] / np.linalg.norm(points[:, :3], axis=1)))
    medians = [np.median(elevation[ring == k]) for k in range(16)]
    assert np.all(np.diff(medians) < 0), "rings in the file run from the top beam down"
    np.testing.assert_allclose(medians, np.linspace(15, -15, 16), atol=0.3)


def test_higher_dropout_measures_a_lower_return_rate(tiny):
    base, worse = (statistics.sequence_statistics(d) for d in tiny)
    assert base["columns"] == pytest.approx(1800, rel=0.01)
    # Random dropout 0.2 instead of 0.02 keeps 0.8 / 0.98 of the returns.
    assert worse["return_rate"] / base["return_rate"] == pytest.approx(0.8 / 0.98, abs=0.04)
    assert worse["interior_drop"] > base["interior_drop"] + 0.1
    assert worse["points_per_scan"]["mean"] < 0.85 * base["points_per_scan"]["mean"]


def test_simstats_command_writes_table_figure_and_json(tiny, tmp_path, capsys):
    base, worse = tiny
    first = tmp_path / "first"
    assert main(["simstats", "--sim", str(base), "--sim-label", "vlp16", "--out", str(first)]) == 0
    out = tmp_path / "second"
    assert main(["simstats", "--sim", str(worse), "--sim-label", "lossy", "--also",
                 f"vlp16={first / 'stats_vlp16.json'}", "--out", str(out)]) == 0
    table = (out / "comparison.md").read_text()
    assert "| statistic | lossy | vlp16 |" in table and "interior dropout" in table
    assert (out / "comparison.png").stat().st_size > 10_000
    assert "return rate" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["simstats", "--out", str(out)])


# ---------------------------------------------------------------- profiles
def test_sensor_names_and_beam_tables():
    assert {"hdl64", "vlp16", "vlp32", "vlp32c", "os128", "os1-64", "os1-128"} <= set(SENSORS)
    for alias, name in ALIASES.items():
        assert get_profile(alias) is get_profile(name)
    vlp16 = get_profile("vlp16")
    np.testing.assert_allclose(np.degrees(vlp16.elevations), np.arange(15, -16, -2), atol=1e-9)
    assert vlp16.columns == 1800  # 0.2 deg at 10 Hz
    vlp32 = get_profile("vlp32c")
    assert vlp32.beams == 32 and vlp32.columns == 1800
    assert np.degrees(vlp32.elevations).max() == pytest.approx(15.0) and np.degrees(vlp32.elevations).min() == \
        pytest.approx(-25.0)
    for name, beams, columns in (("os1-64", 64, 1024), ("os1-128", 128, 2048)):
        p = get_profile(name)
        el = np.degrees(p.elevations)
        assert (p.beams, p.columns) == (beams, columns)
        assert el.max() == pytest.approx(22.5) and el.min() == pytest.approx(-22.5)
        np.testing.assert_allclose(np.diff(el), -45.0 / (beams - 1), atol=1e-9)  # uniform


def test_hdl64_shadow_is_the_measured_kitti_car():
    hdl64 = get_profile("hdl64")
    mask = hdl64.blocked_mask()
    az = np.degrees(hdl64.azimuths)
    behind, side = np.abs(az) > 175, np.abs(az - 90) < 5
    assert mask[:, behind].sum(axis=0).min() >= 11  # the trunk
    assert not mask[:, side].any()
    assert not mask[:64 - max(hdl64.blocked_beams)].any(), "only the lowest rings see the car"
    assert not get_profile("vlp16").blocked_mask().any()


def test_os1_64_scan(tmp_path):
    seq = simulate_sequence(tmp_path, scans=1, seed=3, sensor="os1-64", scenario="parking", progress=False)
    s = statistics.sequence_statistics(seq)
    assert s["columns"] == pytest.approx(1024, rel=0.01)
    assert 30_000 < s["points_per_scan"]["mean"] < 64 * 1024
    # The rings below the horizon all see the ground: each is found at its beam's elevation (the
    # upper ones see sky and the store, so some are empty and the count of rings found is lower).
    points = kitti.read_scan(seq / "velodyne" / "000000.bin")
    ring = statistics.ring_index(points)
    elevation = np.degrees(np.arcsin(points[:, 2] / np.linalg.norm(points[:, :3], axis=1)))
    lowest = [np.median(elevation[ring == k]) for k in range(ring.max() - 29, ring.max() + 1)]
    np.testing.assert_allclose(lowest, np.degrees(get_profile("os1-64").elevations[-30:]), atol=0.2)


def test_hdl64_is_deterministic_and_kitti_like(tmp_path):
    a = simulate_sequence(tmp_path / "a", scans=1, seed=9, sensor="hdl64", scenario="parking", progress=False)
    b = simulate_sequence(tmp_path / "b", scans=1, seed=9, sensor="hdl64", scenario="parking", progress=False)
    scan = (a / "velodyne" / "000000.bin").read_bytes()
    assert scan == (b / "velodyne" / "000000.bin").read_bytes()
    assert (a / "labels" / "000000.label").read_bytes() == (b / "labels" / "000000.label").read_bytes()
    # The car's shadow measured back from the scan is the table it was made with.
    assert statistics.blocked_beams(a).tolist() == list(get_profile("hdl64").blocked_beams)
    s = statistics.sequence_statistics(a)
    # KITTI (docs/SIMULATOR.md): 0.9 % interior dropout, 0.9-1.1 cm ground noise within 20 m, a
    # tenth of the points at intensity 0 and the median near 0.3. The bounds leave room for the scene.
    assert s["interior_drop"] < 0.04
    assert 0.007 < statistics.pooled(s["ground_range_noise_by_range"], 5, 20) < 0.015
    share = np.asarray(s["intensity_histogram"]["share"])
    assert 0.02 < share[0] < 0.2
    assert 0.2 < s["intensity_quantiles"][1] < 0.4


@pytest.mark.skipif(not REAL.is_dir(), reason="needs ../shared/data (the real KITTI scans)")
def test_real_kitti_statistics():
    s = statistics.sequence_statistics(REAL, every=8)
    assert 113_000 <= s["points_per_scan"]["min"] and s["points_per_scan"]["max"] <= 126_000
    assert s["rings_per_scan"] in (64, 65)  # 64 lasers; the file's start cuts one ring in two
    assert s["columns"] == pytest.approx(2012, rel=0.02)
    assert s["interior_drop"] < 0.02
    assert 0.007 < statistics.pooled(s["ground_range_noise_by_range"], 5, 20) < 0.013
    blocked = statistics.blocked_beams(REAL, every=8)
    assert blocked.tolist() == list(get_profile("hdl64").blocked_beams)
