"""The kinematic baseline: its closed form without windows, mass, motion, masking and clamping."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import ndtr

from service.contract.schemas import Scene
from service.occupancy.grid import GridSpec
from service.occupancy.kinematic import KinematicConfig, KinematicPredictor, kinematic_heatmaps
from service.occupancy.motion import propagate_ctra_each
from service.occupancy.scene_arrays import ego_grid, scene_arrays
from tests.scenes import participant, scene

TIMES = [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]


def _reference(sc: Scene, grid: GridSpec, cfg: KinematicConfig) -> np.ndarray:
    """The closed form evaluated at every cell for every participant, combined as 1 - prod(1 - p)."""
    arr = scene_arrays(sc)
    tau = arr.other_last_seen[:, None] + np.asarray(TIMES)[None, :]
    prop = propagate_ctra_each(arr.others, tau)
    centres = grid.cell_centres_world()
    free = np.ones((len(TIMES), grid.rows, grid.cols))
    for m in range(len(arr.other_ids)):
        for k in range(len(TIMES)):
            t = tau[m, k]
            sl = cfg.sigma_0_m + cfg.c_long_mps * t + 0.5 * cfg.sigma_accel_mps2 * t * t
            sw = cfg.sigma_0_m + cfg.c_lat_mps * t
            d = centres - np.array([prop.x[m, k], prop.y[m, k]])
            c, s = np.cos(prop.heading[m, k]), np.sin(prop.heading[m, k])
            u = c * d[..., 0] + s * d[..., 1]
            v = -s * d[..., 0] + c * d[..., 1]
            half_l, half_w = arr.other_lengths[m] / 2, arr.other_widths[m] / 2
            p = (ndtr((u + half_l) / sl) - ndtr((u - half_l) / sl)) * (
                ndtr((v + half_w) / sw) - ndtr((v - half_w) / sw)
            )
            free[k] *= 1 - p
    return 1 - free


def _scene() -> Scene:
    return Scene.model_validate(
        scene(
            participant("av", 0, 0, 0.3, 10.0),
            participant("a", 20, 2, 0.3, 12.0, accel=-1.0),
            participant("b", -5, 15, -1.2, 6.0, yaw_rate=0.2),
            participant("c", 30, -10, 2.0, 0.0, ptype="pedestrian"),
            participant("d", 10, 5, 0.0, 8.0, ptype="truck"),
        )
    )


def test_windows_match_the_full_closed_form() -> None:
    sc = _scene()
    grid = ego_grid(sc, GridSpec())
    cfg = KinematicConfig()
    fast = kinematic_heatmaps(scene_arrays(sc), grid, TIMES, cfg)
    ref = _reference(sc, grid, cfg)
    assert fast.shape == (6, 192, 192) and fast.dtype == np.float32
    # Truncation at 3 sigma drops at most 2 * (1 - Phi(3)) ~ 0.27 % of a participant's probability.
    np.testing.assert_allclose(fast, ref, atol=6e-3)


def test_mass_equals_the_footprint_area() -> None:
    sc = Scene.model_validate(scene(participant("av", 0, 0, 0, 0.0), participant("car", 15, 0, 0.7, 5.0)))
    h = kinematic_heatmaps(scene_arrays(sc), ego_grid(sc, GridSpec()), TIMES)
    area = 4.6 * 1.9
    for k in range(6):
        assert h[k].sum() * 0.25 == pytest.approx(area, rel=0.03)


def test_the_peak_follows_the_motion() -> None:
    sc = Scene.model_validate(scene(participant("av", 0, 0, 0, 0.0), participant("car", 5, 0, 0, 10.0)))
    h = kinematic_heatmaps(scene_arrays(sc), ego_grid(sc, GridSpec()), TIMES)
    xs = GridSpec().cell_centres_frame()[0]
    for k, t in enumerate(TIMES):
        col = int(np.argmax(h[k].max(axis=0)))
        assert xs[col] == pytest.approx(5 + 10 * t, abs=1.0)


def test_a_braking_vehicle_stops_and_never_reverses() -> None:
    sc = Scene.model_validate(scene(participant("av", -30, 0, 0, 0.0), participant("car", 0, 0, 0, 4.0, accel=-4.0)))
    h = kinematic_heatmaps(scene_arrays(sc), ego_grid(sc, GridSpec()), TIMES)
    xs = GridSpec().cell_centres_frame()[0]
    stop = 30 + 4.0 * 1.0 - 0.5 * 4.0 * 1.0  # ego frame: the car is 30 m ahead and stops after 2 m
    for k in range(2, 6):
        weights = h[k].sum(axis=0)
        assert (weights * xs).sum() / weights.sum() == pytest.approx(stop, abs=0.5)


def test_a_participant_last_seen_early_is_propagated_from_then() -> None:
    body = scene(participant("av", 0, 0, 0, 0.0), participant("car", 5, 0, 0, 10.0, t0=1.0))
    sc = Scene.model_validate(body)  # the car's track ends 1 s before t0 = 2 s
    h = kinematic_heatmaps(scene_arrays(sc), ego_grid(sc, GridSpec()), TIMES)
    xs = GridSpec().cell_centres_frame()[0]
    col = int(np.argmax(h[0].max(axis=0)))
    assert xs[col] == pytest.approx(5 + 10 * 1.5, abs=1.0)


def test_nobody_else_gives_empty_heatmaps() -> None:
    sc = Scene.model_validate(scene(participant("av", 0, 0, 0, 3.0)))
    out = KinematicPredictor().predict([sc], GridSpec(), TIMES)
    assert out.shape == (1, 6, 192, 192) and out.max() == 0.0
