"""Instance-based refinement (paper Alg. 1, DESIGN §5), rule by rule."""
import numpy as np

from insmos_train.data.boxes import CAR, PEDESTRIAN
from insmos_train.refinement import DEFAULTS, Refiner, box_point_sets, refine

CFG = dict(DEFAULTS)


def cluster(centre, n=40, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-0.5, 0.5, (n, 3)) * [3.6, 1.6, 1.2] + centre


def box_at(centre, size=(4.0, 2.0, 1.6)):
    return np.array([*centre, *size, 0.0])


def scene(n_boxes, moving_share, labels=None, prob=None):
    """n_boxes clusters of 40 points; the first moving_share of each cluster's points move."""
    xyz, moving, boxes = [], [], []
    for k in range(n_boxes):
        centre = np.array([8.0 * k, 0.0, 0.0])
        xyz.append(cluster(centre, seed=k))
        m = np.zeros(40, bool)
        m[: int(round(moving_share[k] * 40))] = True
        moving.append(m)
        boxes.append(box_at(centre))
    xyz, moving = np.concatenate(xyz), np.concatenate(moving)
    prob = np.where(moving, 0.9, 1e-7) if prob is None else prob
    labels = np.full(n_boxes, CAR) if labels is None else np.asarray(labels)
    return xyz, moving, prob, np.array(boxes), labels


def test_rule1_box_with_mostly_moving_points_moves_entirely():
    xyz, moving, prob, boxes, labels = scene(2, [0.7, 0.5])
    refined, state = refine(xyz, moving, prob, boxes, labels, np.eye(4), [], CFG)
    assert state.tolist() == [True, False]
    assert refined[:40].all()  # every point of box 0 is moving now
    assert refined[40:].sum() == 20  # box 1 keeps the network's labels


def test_points_outside_boxes_keep_their_label():
    xyz, moving, prob, boxes, labels = scene(1, [1.0])
    extra = np.array([[50.0, 0, 0], [60.0, 0, 0]])
    refined, _ = refine(np.vstack([xyz, extra]), np.r_[moving, True, False], np.r_[prob, 0.9, 0.0], boxes, labels,
                        np.eye(4), [], CFG)
    assert refined[-2:].tolist() == [True, False]


def test_rule2_highly_dynamic_scene_promotes_cars_with_low_confidence():
    # 6 cars with 40 % moving points (> alpha1 = 0.3, < alpha0): more than beta1 = 5 moving cars
    xyz, moving, _, boxes, labels = scene(7, [0.4] * 6 + [0.0])
    prob = np.full(len(xyz), 1e-4)  # above beta0 = 1e-5 everywhere
    refined, state = refine(xyz, moving, prob, boxes, labels, np.eye(4), [], CFG)
    assert state.all()
    # with only 5 such cars the scene is not highly dynamic
    xyz, moving, _, boxes, labels = scene(6, [0.4] * 5 + [0.0])
    _, state = refine(xyz, moving, np.full(len(xyz), 1e-4), boxes, labels, np.eye(4), [], CFG)
    assert not state.any()


def test_rule2_only_applies_to_cars():
    xyz, moving, _, boxes, _ = scene(7, [0.4] * 7)
    labels = np.array([CAR] * 6 + [PEDESTRIAN])
    _, state = refine(xyz, moving, np.full(len(xyz), 1e-4), boxes, labels, np.eye(4), [], CFG)
    assert state.tolist() == [True] * 6 + [False]


def test_rule3_instances_moving_in_past_scans_keep_moving():
    refiner = Refiner(CFG)
    xyz, moving, prob, boxes, labels = scene(1, [1.0])
    # the ego drives 1 m forward per scan; the car stays in the world frame, so it appears 1 m closer
    for k in range(4):
        pose = np.eye(4)
        pose[0, 3] = float(k)
        shifted = xyz - [k, 0, 0]
        refiner(shifted, moving, prob, boxes - [k, 0, 0, 0, 0, 0, 0], labels, pose)
    pose = np.eye(4)
    pose[0, 3] = 4.0
    still = np.zeros(len(xyz), bool)
    refined, state = refiner(xyz - [4, 0, 0], still, np.zeros(len(xyz)), boxes - [4, 0, 0, 0, 0, 0, 0], labels, pose)
    assert state.tolist() == [True]  # matched to a moving box in 4 > theta1 = 3 past scans
    assert refined.all()


def test_rule3_needs_more_than_theta1_matches_and_matching_sizes():
    refiner = Refiner(CFG)
    xyz, moving, prob, boxes, labels = scene(1, [1.0])
    for _ in range(3):  # only three past moving observations
        refiner(xyz, moving, prob, boxes, labels, np.eye(4))
    _, state = refiner(xyz, np.zeros(len(xyz), bool), np.zeros(len(xyz)), boxes, labels, np.eye(4))
    assert state.tolist() == [False]
    refiner = Refiner(CFG)
    for _ in range(5):
        refiner(xyz, moving, prob, boxes, labels, np.eye(4))
    bigger = boxes.copy()
    bigger[:, 3] += 0.5  # sizes differ by more than 0.3 m: no match
    _, state = refiner(xyz, np.zeros(len(xyz), bool), np.zeros(len(xyz)), bigger, labels, np.eye(4))
    assert state.tolist() == [False]


def test_history_is_kept_by_value_and_bounded():
    refiner = Refiner(CFG)
    xyz, moving, prob, boxes, labels = scene(1, [1.0])
    for _ in range(8):
        refiner(xyz, moving, prob, boxes, labels, np.eye(4))
    assert len(refiner.history) == CFG["theta0"]
    boxes[:] = 1000.0  # the caller reuses its arrays: the history must not change
    assert refiner.history[0].boxes[0, 0] == 0.0


def test_ground_points_under_a_box_are_not_taken_in():
    xyz, moving, prob, boxes, labels = scene(1, [1.0])
    ground = np.array([[0.0, 0.0, -0.79], [0.5, 0.2, -0.78]])  # within 3 cm above the box bottom (-0.8)
    refined, _ = refine(np.vstack([xyz, ground]), np.r_[moving, False, False], np.r_[prob, 0, 0], boxes, labels,
                        np.eye(4), [], CFG)
    assert refined[-2:].tolist() == [False, False]


def test_rule3_verdicts_join_the_history_so_a_matched_box_stays_moving():
    """The semantics calibrate was measured with: after 4 scans of moving evidence a box stays
    moving through any number of still scans while it keeps matching (it latches)."""
    refiner = Refiner(CFG)
    xyz, moving, prob, boxes, labels = scene(1, [1.0])
    for _ in range(4):
        refiner(xyz, moving, prob, boxes, labels, np.eye(4))
    still, zero = np.zeros(len(xyz), bool), np.zeros(len(xyz))
    assert all(refiner(xyz, still, zero, boxes, labels, np.eye(4))[1][0] for _ in range(8))
    assert all(bool(p.moving[0]) for p in refiner.history)
    # once the box stops matching (it is gone for theta0 scans) the latch is released
    for _ in range(CFG["theta0"]):
        refiner(xyz, still, zero, np.zeros((0, 7)), labels[:0], np.eye(4))
    assert not refiner(xyz, still, zero, boxes, labels, np.eye(4))[1][0]


def test_alpha_static_makes_a_mostly_static_box_static_and_zero_switches_it_off():
    # box 0: 20 % moving points (below alpha_static 0.3): all static; box 1: 40 % keeps its labels;
    # box 2: 70 % moves by rule 1 whatever alpha_static says.
    xyz, moving, prob, boxes, labels = scene(3, [0.2, 0.4, 0.7])
    extra = np.array([[100.0, 0, 0]])  # a moving point in no box keeps its label
    xyz, moving, prob = np.vstack([xyz, extra]), np.r_[moving, True], np.r_[prob, 0.9]
    refined, state = refine(xyz, moving, prob, boxes, labels, np.eye(4), [], dict(CFG, alpha_static=0.3))
    assert state.tolist() == [False, False, True]
    assert not refined[:40].any() and refined[40:80].sum() == 16 and refined[80:120].all() and refined[-1]
    off, _ = refine(xyz, moving, prob, boxes, labels, np.eye(4), [], CFG)  # the default: the paper's rules
    assert CFG["alpha_static"] == 0.0 and off[:40].sum() == 8


def test_a_point_in_a_moving_and_a_static_box_stays_moving():
    xyz, moving, prob, boxes, labels = scene(1, [1.0])
    inner = box_at([1.0, 0.0, 0.0], size=(1.6, 2.0, 1.6))  # a smaller box over the cluster's right part
    both = np.vstack([boxes, inner])
    shared = box_point_sets(xyz, inner[None], CFG["z_lift"])[0]
    moving = moving.copy()
    moving[shared] = False  # the inner box: no moving point (static by alpha_static); box 0 still moves
    refined, state = refine(xyz, moving, prob, both, np.array([CAR, CAR]), np.eye(4), [],
                            dict(CFG, alpha0=0.3, alpha_static=0.2))
    assert 0 < len(shared) < 28 and state.tolist() == [True, False]
    assert refined.all()  # every point is in the moving box 0


def test_scans_not_remembered_do_not_join_the_history():
    """The segmenter passes remember=False on partial windows: their boxes cannot feed rule 3."""
    refiner = Refiner(CFG)
    xyz, moving, prob, boxes, labels = scene(1, [1.0])
    for _ in range(8):
        assert refiner(xyz, moving, prob, boxes, labels, np.eye(4), remember=False)[1][0]  # answered all the same
    assert len(refiner.history) == 0
    still, zero = np.zeros(len(xyz), bool), np.zeros(len(xyz))
    assert not refiner(xyz, still, zero, boxes, labels, np.eye(4))[1][0]  # no latch from the unremembered scans
