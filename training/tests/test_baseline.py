"""The free-space (visibility) baseline: a mover in front of a wall is seen through, nothing static is."""
import numpy as np

from insmos_train.baseline import FreeSpaceBaseline, FreeSpaceConfig, RangeImage, baseline_sequence


def scene(car_y: float, ego_x: float = 0.0) -> np.ndarray:
    """A wall at x = 20 and a 2 m wide panel (a car's side) at x = 10 centred at y = car_y, as a
    sensor at (ego_x, 0, 0) sees them: the wall points behind the panel are hidden. World frame."""
    ys, zs = np.meshgrid(np.arange(-10, 10, 0.05), np.arange(-1.0, 2.0, 0.1))
    wall = np.stack([np.full(ys.size, 20.0), ys.ravel(), zs.ravel()], 1)
    ys, zs = np.meshgrid(np.arange(car_y - 1, car_y + 1, 0.05), np.arange(-0.5, 1.0, 0.1))
    car = np.stack([np.full(ys.size, 10.0), ys.ravel(), zs.ravel()], 1)
    # a wall point is hidden when its ray from the sensor crosses the panel
    t = (10.0 - ego_x) / (wall[:, 0] - ego_x)
    y_at, z_at = wall[:, 1] * t, wall[:, 2] * t
    hidden = (np.abs(y_at - car_y) < 1.0) & (z_at > -0.5) & (z_at < 1.0)
    pts = np.concatenate([wall[~hidden], car]).astype(np.float32)
    is_car = np.r_[np.zeros((~hidden).sum(), bool), np.ones(len(car), bool)]
    return np.c_[pts, np.zeros(len(pts), np.float32)], is_car


def pose_at(x: float) -> np.ndarray:
    pose = np.eye(4)
    pose[0, 3] = x
    return pose


def run(car_speed: float, scans: int = 6, ego_speed: float = 0.5):
    baseline = FreeSpaceBaseline(n_scans=5)
    for k in range(scans):
        ego_x = ego_speed * k
        world, is_car = scene(-4.0 + car_speed * k, ego_x)
        sensor = world.copy()
        sensor[:, 0] -= ego_x  # the sensor frame of an ego at (ego_x, 0, 0)
        moving = baseline.process(sensor, pose_at(ego_x), 0.1 * k)
    return moving, is_car


def test_a_mover_in_front_of_a_wall_is_seen_through():
    moving, is_car = run(car_speed=1.0)
    # the panel's front half covers places the earlier scans saw the wall through
    assert moving[is_car].mean() > 0.4
    assert not moving[~is_car].any()


def test_a_static_scene_has_no_movers():
    moving, _ = run(car_speed=0.0)
    assert not moving.any()


def test_range_image_keeps_the_nearest_return_and_blocks_rays_near_it():
    cfg = FreeSpaceConfig(halo=1)
    image = RangeImage(np.array([[10.0, 0.0, 0.0], [30.0, 0.0, 0.0]]), cfg)
    assert image.seen_through(np.array([[5.0, 0.0, 0.0]]))[0]  # 10 m measured beyond 5 m
    assert not image.seen_through(np.array([[9.9, 0.0, 0.0]]))[0]  # within the margin
    assert not image.seen_through(np.array([[20.0, 0.0, 0.0]]))[0]  # the nearest return blocks it
    assert not image.seen_through(np.array([[0.0, 5.0, 0.0]]))[0]  # no return that way: unknown


def test_the_command_labels_a_simulated_mover(tmp_path, sim_vlp16):
    from insmos_train.evaluate import evaluate

    results = {}
    for votes in (1, 2):
        out = tmp_path / f"votes{votes}"
        baseline_sequence(sim_vlp16, out, n_scans=10, cfg=FreeSpaceConfig(min_votes=votes), progress=False)
        results[votes] = evaluate(out, sim_vlp16, first=9)
    default = results[FreeSpaceConfig().min_votes]
    assert default["moving_iou"] > 0.15 and default["precision"] > 0.2 and default["recall"] > 0.4
    # fewer votes needed: more found, less precise
    assert results[1]["recall"] >= results[2]["recall"] and results[1]["precision"] <= results[2]["precision"]
