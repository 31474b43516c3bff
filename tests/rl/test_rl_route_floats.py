"""The route projection and interpolation in plain floats give numpy's numbers, bit for bit."""

from __future__ import annotations

import numpy as np

from sim_client.env import EnvConfig, PoraDrivingEnv


def test_plain_float_route_geometry_is_numpys(catalogue) -> None:
    rng = np.random.default_rng(0)
    checked = 0
    for name in ("gen-signalised-4way", "gen-highway-3lane"):
        # No server is called: the state observation, and the client never asked.
        cfg = EnvConfig(
            scenario_dir=catalogue[name], observation="state", warmup_s=5.0, server_url="http://127.0.0.1:9"
        )
        env = PoraDrivingEnv(cfg)
        try:
            for seed in range(6):
                env.reset(seed=seed)
                assert env._seg_rows is not None  # the catalogue's routes are short
                # Points around the route, beside its vertices (both neighbouring segments end
                # there: the ties) and on them, and arc lengths at, between and beyond its knots.
                pts = env.route[rng.integers(0, len(env.route), 300)] + rng.normal(0.0, 4.0, (300, 2))
                near = np.repeat(env.route, 20, axis=0) + rng.normal(0.0, 1e-3, (20 * len(env.route), 2))
                for x, y in np.concatenate([pts, near, env.route]).tolist():
                    assert env._route_progress(x, y) == env._route_progress_arrays(x, y)
                    checked += 1
                end = env._route_end
                arcs = np.concatenate([rng.uniform(-5.0, end + 5.0, 300), env.route_s, [0.0, end]])
                for s in arcs.tolist():
                    c = min(max(s, 0.0), end)
                    want = (
                        float(np.interp(c, env.route_s, env._route_x)),
                        float(np.interp(c, env.route_s, env._route_y)),
                    )
                    assert env._route_point(s) == want
        finally:
            env.close()
    assert checked > 1000
