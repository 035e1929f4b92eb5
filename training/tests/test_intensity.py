"""intensity.py: the sensor's intensity range decided once (as insmos::IntensityRange)."""
import numpy as np
import torch

from insmos_train.intensity import IntensityRange, divisor_for, p99
from insmos_train.network import InsMOS
from insmos_train.segmenter import Segmenter


def ramp(n, top):
    p = np.zeros((n, 4), np.float32)
    p[:, 3] = top * np.arange(n, dtype=np.float32) / (n - 1)
    return p


def test_the_smallest_known_range_holding_the_99th_percentile():
    assert [divisor_for(v) for v in (0.0, 1.0, 1.01, 255.0, 4000.0, 3e38)] == [1, 1, 255, 255, 65535, 65535]
    p = ramp(101, 100.0)
    p[5, 3] = np.nan
    assert p99(p[:, 3]) == 99.0  # as the C++ test: k = floor(0.99 * 99) of 100 finite values
    assert p99(np.zeros(0)) is None


def test_velodyne_values_are_divided_from_the_first_scan_on():
    r = IntensityRange()
    out, decided = r.normalise(np.zeros((0, 4), np.float32))
    assert not decided and r.divisor is None
    out, decided = r.normalise(ramp(1000, 255.0))
    assert decided and r.divisor == 255.0 and out[-1, 3] == 1.0
    later, decided = r.normalise(ramp(10, 1.0))
    assert not decided and np.isclose(later[-1, 3], 1 / 255)


def test_hostile_outliers_neither_decide_nor_escape_the_range():
    p = ramp(1000, 1.0)
    p[:5, 3] = 3e38
    p[10, 3], p[11, 3] = -5.0, np.inf
    out, decided = IntensityRange().normalise(p)
    assert decided and out[0, 3] == 1.0 and out[10, 3] == 0.0 and np.isinf(out[11, 3])
    assert p[0, 3] == np.float32(3e38)  # the caller's array is untouched


def test_the_segmenter_gives_velodyne_intensities_the_labels_of_unit_ones(sim_vlp16, tiny_cfg):
    from insmos_train.data.kitti import Sequence

    seq = Sequence(sim_vlp16)
    torch.manual_seed(0)
    model = InsMOS(tiny_cfg)
    unit, velodyne = Segmenter(model), Segmenter(model)
    same = total = 0
    for i in range(6):
        pts = seq.scan(i)
        scaled = pts.copy()
        scaled[:, 3] *= 255
        a = unit.process(pts, seq.pose(i), seq.time(i))
        b = velodyne.process(scaled, seq.pose(i), seq.time(i))
        assert (b.intensity_divisor_decided is not None) == (i == 0)
        same += int((a.moving == b.moving).sum())
        total += len(a.moving)
    assert velodyne.intensity.divisor == 255.0 and unit.intensity.divisor == 1.0
    assert same >= 0.999 * total
