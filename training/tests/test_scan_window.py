"""The scan window: past scans by timestamp, alignment, reset on time jumps, invalid points."""
import numpy as np

from insmos_train.scan_window import ScanWindow, align, quantize_4d, stack_window, transform_points, window_indices


def pose_x(x):
    p = np.eye(4)
    p[0, 3] = x
    return p


def scan(value, n=5):
    return np.full((n, 4), value, np.float32)


def test_offline_window_indices():
    assert window_indices(9, 10, 1) == list(range(9, -1, -1))
    assert window_indices(3, 10, 1) == [3, 2, 1, 0]
    assert window_indices(9, 5, 2) == [9, 7, 5, 3, 1]


def test_online_window_picks_scans_closest_to_j_delta_t_ago():
    w = ScanWindow(n_scans=3, delta_t=0.1, max_range=100)
    for k in range(5):  # a 20 Hz sensor
        w.push(scan(k), pose_x(0), 0.05 * k)
    frames = w.frames()
    assert [j for j, _ in frames] == [0, 1, 2]
    assert [float(p[0, 3]) for _, p in frames] == [4.0, 2.0, 0.0]  # stamps 0.2, 0.1, 0.0


def test_missing_past_scans_are_skipped_not_substituted():
    w = ScanWindow(n_scans=4, delta_t=0.1, max_range=100)
    w.push(scan(0), pose_x(0), 0.0)
    w.push(scan(1), pose_x(0), 0.3)  # 0.1 and 0.2 s ago are missing
    assert [j for j, _ in w.frames()] == [0, 3]


def test_backward_time_jump_resets_the_history():
    w = ScanWindow(n_scans=3, delta_t=0.1, max_range=100)
    for k in range(3):
        w.push(scan(k), pose_x(0), 10 + 0.1 * k)
    w.push(scan(9), pose_x(0), 5.0)  # a looped bag
    assert w.resets == 1
    assert [j for j, _ in w.frames()] == [0]


def test_past_scans_are_aligned_into_the_current_frame():
    w = ScanWindow(n_scans=2, delta_t=0.1, max_range=100)
    w.push(np.array([[10, 0, 0, 1]], np.float32), pose_x(0), 0.0)
    w.push(np.array([[7, 0, 0, 1]], np.float32), pose_x(3), 0.1)  # the ego moved 3 m forward
    (_, cur), (_, past) = w.frames()
    assert np.allclose(past[0, :3], [7, 0, 0])  # the static point is where the current scan sees it
    assert np.allclose(align(past, pose_x(3), pose_x(0))[0, :3], [10, 0, 0])


def test_alignment_is_the_cores_left_to_right_float64_sum_rounded_once():
    # every coordinate as scan_window.cpp's transform_rows computes it: r0 x + r1 y + r2 z + t in
    # double, left to right, one rounding to float; Python's float arithmetic is IEEE double
    rng = np.random.default_rng(3)
    points = (rng.standard_normal((200, 4)) * 40).astype(np.float32)
    angle = 0.7
    T = np.eye(4)
    T[:3, :3] = [[np.cos(angle), -np.sin(angle), 0.01], [np.sin(angle), np.cos(angle), -0.02], [0.003, 0.02, 1.0]]
    T[:3, 3] = [12.345678, -3.21, 0.5]
    exact = transform_points(points, T)
    out = align(points, T, np.eye(4))
    for p, e, o in zip(points, exact, out):
        x, y, z = (float(v) for v in p[:3])
        want = [float(T[d, 0]) * x + float(T[d, 1]) * y + float(T[d, 2]) * z + float(T[d, 3]) for d in range(3)]
        assert e.tolist() == want
        assert o[:3].tolist() == [float(np.float32(w)) for w in want] and o[3] == p[3]


def test_invalid_points_never_enter_the_window():
    w = ScanWindow(n_scans=2, delta_t=0.1, max_range=50)
    pts = np.array([[1, 1, 1, 0], [np.nan, 0, 0, 0], [np.inf, 0, 0, 0], [60, 0, 0, 0], [0, 0, 0, np.nan]], np.float32)
    mask = w.push(pts, pose_x(0), 0.0)
    assert mask.tolist() == [True, False, False, False, False]
    assert len(w.frames()[0][1]) == 1


def test_4d_quantisation_and_time_coordinate():
    points, t = stack_window([(0, np.array([[0.05, -0.05, 0.19, 0]], np.float32)),
                              (2, np.array([[1.0, 0, 0, 0]], np.float32))])
    assert t.tolist() == [0, -2]
    assert quantize_4d(points, t, 0.1).tolist() == [[0, -1, 1, 0], [10, 0, 0, -2]]
