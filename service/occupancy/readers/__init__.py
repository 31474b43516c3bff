"""Readers of recorded trajectories (SPEC section 4): each turns one public format into
`Recording`s, which give SPEC scenes at any present t0 and the recorded future after it.

| module | format | data |
| --- | --- | --- |
| `argoverse1` | Argoverse 1 forecasting (one parquet of the CSV rows) | `data/real/argoverse1/` |
| `commonroad` | CommonRoad XML (2018b and 2020a) with lanelet maps | `data/real/commonroad/` |
| `ethucy` | ETH/UCY pedestrian tracks (frame, id, x, y; 2.5 Hz) | `data/real/eth-ucy/` |
| `scenarionet` | ScenarioNet pickles (Waymo, nuScenes) | `data/holdout/realworld/` (evaluation only) |

The Argoverse 2 format has its own reader, `service.occupancy.av2_format`.
"""
