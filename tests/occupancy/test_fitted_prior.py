"""The fitted kinematic prior: its closed-form Brier terms against slow lattice sums, a fit that
recovers a known spread, table interpolation against a slow reference, the store round trip, and
the spread hook leaving today's kinematic predictor exactly as it was. The stored prior:
tests/model_store/test_prior_store.py."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.special import ndtr

from service.cli.main import main
from service.contract.schemas import Scene
from service.occupancy.fitted_prior import (
    ACCEL_EDGES,
    CLASSES,
    SPEED_EDGES,
    FittedPriorParams,
    accel_bin,
)
from service.occupancy.grid import GridSpec
from service.occupancy.kinematic import KinematicConfig, KinematicPredictor, kinematic_heatmaps
from service.occupancy.prior_fit import SIGMA_GRID, MotionSamples, brier_terms, fit_prior
from service.occupancy.scene_arrays import scene_arrays

FIXTURES = Path(__file__).parent / "fixtures"
TIMES = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)


PHASES = 4096


def _lattice_terms(size: float, err: float, sigma: float, res: float) -> tuple[float, float]:
    """Slow reference: sum_u P^2 and sum_u P y on the cell lattice, averaged over PHASES lattice phases."""
    a = c = 0.0
    half = int((size / 2 + 10 * sigma + abs(err)) / res) + 2
    for ph in (np.arange(PHASES) + 0.5) / PHASES:
        u = (np.arange(-half, half + 1) + ph) * res
        p = ndtr((u + size / 2) / sigma) - ndtr((u - size / 2) / sigma)
        y = (np.abs(u - err) < size / 2).astype(np.float64)
        a += float((p * p).sum())
        c += float((p * y).sum())
    return a / PHASES, c / PHASES


@pytest.mark.parametrize(
    ("size", "err", "sigma"), [(4.6, 0.0, 0.8), (1.9, 0.7, 0.3), (0.6, -2.0, 1.5), (10.0, 3.0, 6.0)]
)
def test_brier_terms_match_the_lattice_sums(size: float, err: float, sigma: float) -> None:
    a, c = brier_terms(np.array([size]), np.array([err]), np.array([sigma]))
    ra, rc = _lattice_terms(size, err, sigma, 0.5)
    # Averaged over the lattice's phase, a lattice sum is exactly the integral / res; the reference's
    # midpoint rule over PHASES phases is exact to O(PHASES^-2) for the smooth P^2, and off by at most
    # one phase step per jump of y (two jumps, each of height <= max P <= 1) for P y.
    assert a[0, 0] == pytest.approx(ra, rel=1e-6)
    assert abs(c[0, 0] - rc) <= 2.0 / PHASES


def _synthetic(n: int, sigma_long: float, sigma_lat: float, speed: float, rng: np.random.Generator) -> MotionSamples:
    k = len(TIMES)
    return MotionSamples(
        cls=np.zeros(n, np.int64),
        speed=np.full(n, speed),
        accel=np.zeros(n),
        length=np.full(n, 4.6),
        width=np.full(n, 1.9),
        e_long=rng.normal(0.0, sigma_long, (n, k)) * np.asarray(TIMES) / 3.0,
        e_lat=rng.normal(0.0, sigma_lat, (n, k)) * np.asarray(TIMES) / 3.0,
        valid=np.ones((n, k), bool),
        source=np.zeros(n, np.int64),
        sources=["synthetic"],
    )


def test_the_minimum_brier_fit_recovers_a_gaussian_spread() -> None:
    """Min-Brier is consistent for Gaussian residuals: E[y] is the blurred footprint, so the score is
    ||p_s - p_sigma||^2 + const, minimal at s = sigma. Checked to one grid step plus sampling error."""
    rng = np.random.default_rng(3)
    ms = _synthetic(6000, 3.0, 1.2, 8.0, rng)
    p = fit_prior(ms, TIMES)
    s = int(np.searchsorted(SPEED_EDGES, 8.0, side="right") - 1)
    step = SIGMA_GRID[1] / SIGMA_GRID[0]
    for k, t in enumerate(TIMES):
        for got, true in ((p.sigma_long[0, 1, k, s], 3.0 * t / 3.0), (p.sigma_lat[0, 1, k, s], 1.2 * t / 3.0)):
            assert true / step**1.5 <= got <= true * step**1.5, (t, got, true)
    # every other cell was filled from the one fitted bin: finite everywhere
    assert np.isfinite(p.sigma_long).all() and np.isfinite(p.sigma_lat).all()


def _params(rng: np.random.Generator) -> FittedPriorParams:
    shape = (len(CLASSES), len(ACCEL_EDGES) + 1, len(TIMES), len(SPEED_EDGES) - 1)
    sl = np.sort(rng.uniform(0.1, 5.0, shape), axis=2)
    sw = np.sort(rng.uniform(0.1, 2.0, shape), axis=2)
    return FittedPriorParams(TIMES, sl, sw, np.ones(shape, np.int64))


def test_sigmas_interpolate_like_the_slow_reference() -> None:
    rng = np.random.default_rng(1)
    p = _params(rng)
    m = 40
    cls = rng.integers(0, len(CLASSES), m)
    v = rng.uniform(0.0, 45.0, m)
    a = rng.uniform(-3.0, 3.0, m)
    tau = rng.uniform(0.0, 4.0, (m, 5))
    got_l, got_w = p.sigmas(cls, v, a, tau)
    centres = p.speed_centres
    knots = [0.0, *TIMES]
    for i in range(m):
        ab = int(accel_bin(np.array([a[i]]))[0])
        for table, got in ((p.sigma_long, got_l), (p.sigma_lat, got_w)):
            at_v = [float(np.interp(v[i], centres, table[cls[i], ab, k])) for k in range(len(TIMES))]
            vals = [p.sigma_0_m, *at_v]
            for j, t in enumerate(tau[i]):
                if t <= knots[-1]:
                    want = float(np.interp(t, knots, vals))
                else:  # linear past the last knot
                    want = vals[-1] + (vals[-1] - vals[-2]) * (t - knots[-1]) / (knots[-1] - knots[-2])
                assert got[i, j] == pytest.approx(max(want, 0.05), rel=1e-12, abs=1e-12)


def _stopped_scene() -> Scene:
    ego = [{"t_s": 0.1 * i, "x": -2.0, "y": 0.0, "heading": 0.0, "vx": 0.0, "vy": 0.0} for i in range(20)]
    car = [{"t_s": 0.1 * i, "x": 20.0, "y": 0.0, "heading": 0.0, "vx": 0.0, "vy": 0.0} for i in range(20)]
    return Scene(ego_id="av", participants=[{"id": "av", "track": ego}, {"id": "c", "track": car}])


def test_the_spread_hook_with_todays_sigmas_is_todays_predictor() -> None:
    sc = _stopped_scene()
    arr = scene_arrays(sc)
    g = GridSpec().with_frame(float(arr.ego.x[0]), float(arr.ego.y[0]), float(arr.ego.heading[0]))
    cfg = KinematicConfig()

    def todays(_: object, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (
            cfg.sigma_0_m + cfg.c_long_mps * tau + 0.5 * cfg.sigma_accel_mps2 * tau**2,
            cfg.sigma_0_m + cfg.c_lat_mps * tau,
        )

    np.testing.assert_array_equal(kinematic_heatmaps(arr, g, TIMES, spread=todays), kinematic_heatmaps(arr, g, TIMES))


def test_todays_prior_fades_a_stopped_car() -> None:
    """The issue's figures (0.92 ... 0.16): the hand-set spread grows with the horizon at speed 0."""
    h = KinematicPredictor().predict([_stopped_scene()], GridSpec(), TIMES)[0]
    g = GridSpec()
    centre = h[:, int((0.0 - g.y_min) / g.resolution_m), int((22.0 - g.x_min) / g.resolution_m)]
    np.testing.assert_allclose(centre, [0.924, 0.793, 0.566, 0.367, 0.238, 0.160], atol=1e-3)


def test_fit_prior_cli_refuses_holdout_and_fits_a_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    held = tmp_path / "holdout" / "x"
    held.mkdir(parents=True)
    assert main(["train", "fit-prior", "--data", str(held), "--out", str(tmp_path / "p.json")]) == 2
    assert "--data" in capsys.readouterr().err
    (tmp_path / "store" / "taken" / "1").mkdir(parents=True)
    taken = ["--store", "taken/1", "--store-root", str(tmp_path / "store")]
    assert main(["train", "fit-prior", "--data", str(FIXTURES / "train-mini"), "--out", "x.json", *taken]) == 2
    assert "--store" in capsys.readouterr().err
    out = tmp_path / "prior.json"
    args = ["--data", str(FIXTURES / "train-mini"), "--out", str(out), "--min-count", "5", "--eval-limit", "2"]
    rc = main(["train", "fit-prior", *args, "--quiet"])
    assert rc == 0
    p = FittedPriorParams.load(out)
    assert p.provenance is not None and p.provenance["samples"] > 0
    assert math.isfinite(float(p.sigma_long.max()))
