"""The use cases every transport serves: requests (the pydantic contract) in, responses out.

`pora score`, the REST routes and the gRPC servicer are thin adapters over `Engine`. The
prediction step is separate (`predict`), so a server can batch it across requests and hand
each request its own heatmaps (`pora(..., heatmaps=...)`).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from pydantic import TypeAdapter

from service.contract.errors import RequestError
from service.contract.schemas import (
    CandidateResult,
    DensityValue,
    GridParams,
    HeatmapSet,
    HeatmapsRequest,
    HeatmapsResponse,
    ModelInfo,
    PoraRequest,
    PoraResponse,
    Scene,
    SurrogateResult,
    SurrogatesRequest,
    SurrogatesResponse,
    ttc_value,
)
from service.occupancy.grid import GridSpec
from service.occupancy.kinematic import KinematicPredictor
from service.occupancy.motion import constant_velocity, propagate_ctra_each
from service.occupancy.prediction import DEFAULT_DT_S, DEFAULT_STEPS, Prediction, predict_scenes
from service.occupancy.predictor import Predictor
from service.occupancy.scene_arrays import scene_arrays
from service.risk.density import density
from service.risk.pora import PoraConfig, decide, pora
from service.risk.safety_box import BoxGeometry
from service.risk.trajectory import CandidateSpanError, CandidateStates, av_path_at, sample_candidates
from service.risk.ttc1 import ttc1
from service.risk.ttc2 import ttc2

__all__ = ["Engine"]

TTC2_CLOCK_S = 0.05  # coarse search clock of TTC-2 (refined to 1 ms)
TTC1_CLOCK_S = 0.1  # evaluation clock of TTC-1 along the candidate


def _grid_spec(grid: GridParams | None) -> GridSpec:
    g = grid or GridParams()
    return GridSpec(g.resolution_m, g.rows, g.cols, g.x_min, g.y_min)


_RESULTS = TypeAdapter(list[CandidateResult])


def _candidate_arrays(req: PoraRequest | SurrogatesRequest) -> tuple[CandidateStates, list[str]]:
    """The candidates' states, padded (`CandidateStates`), and their ids: from the request's block, the one
    representation every form of candidates is converted into (service/contract/state_block.py)."""
    block = req.candidate_block()
    return CandidateStates.from_flat(block.states(), np.asarray(block.lengths)), list(block.ids)


def _candidate_field(req: PoraRequest, index: int) -> str:
    return f"candidates[{index}].states" if req.candidates_block is None else f"candidates_block.ids[{index}]"


@dataclass
class Engine:
    """Predictors by name, the default one, and the served PORA defaults (a calibrated beta)."""

    predictors: Mapping[str, Predictor] = field(default_factory=lambda: {"kinematic": KinematicPredictor()})
    default: str = "kinematic"
    default_beta: float = 1.0
    device: str = "cpu"

    def predictor(self, name: str | None) -> Predictor:
        key = name or self.default
        if key not in self.predictors:
            raise RequestError("predictor", f"unknown predictor {key!r}; available: {sorted(self.predictors)}")
        return self.predictors[key]

    def model_info(self, name: str | None = None) -> ModelInfo:
        p = self.predictor(name)
        return ModelInfo(name=p.name, version=p.version)

    # ------------------------------------------------------------------ prediction

    def times_for(self, scene: Scene, steps: int | None, dt_s: float | None) -> list[float]:
        k, dt = steps or DEFAULT_STEPS, dt_s or DEFAULT_DT_S
        return [scene.t0 + (i + 1) * dt for i in range(k)]

    def predict(
        self,
        scenes: Sequence[Scene],
        predictor: str | None = None,
        steps: int | None = None,
        dt_s: float | None = None,
        grid: GridParams | None = None,
    ) -> list[Prediction]:
        """Heatmaps for a batch of scenes sharing predictor, K, dt and grid (one model call)."""
        if not scenes:
            return []
        model = self.predictor(predictor)
        spec = _grid_spec(grid)
        rel = [(i + 1) * (dt_s or DEFAULT_DT_S) for i in range(steps or DEFAULT_STEPS)]
        return predict_scenes(model, scenes, spec, rel)

    def heatmaps(self, req: HeatmapsRequest, prediction: Prediction | None = None) -> HeatmapsResponse:
        pred = prediction or self.predict([req.scene], req.predictor, req.steps, req.dt_s, req.grid)[0]
        return pred.to_set(req.encoding, request_id=req.request_id, model=self.model_info(req.predictor))

    # ------------------------------------------------------------------ PORA

    def pora(self, req: PoraRequest, prediction: Prediction | None = None) -> PoraResponse:
        t_start = time.perf_counter()
        timing: dict[str, float] = {}
        if req.heatmaps is not None:
            hm: HeatmapSet = req.heatmaps
            array = hm.array()
            geometry = GridSpec.of_set(hm)
            times = list(hm.times_s)
            model = ModelInfo(name="precomputed", version="-")
            initial_heading = None
        else:
            assert req.scene is not None
            t_pred = time.perf_counter()
            pred = prediction or self.predict([req.scene], req.predictor, req.steps, req.dt_s, req.grid)[0]
            timing["predict"] = (time.perf_counter() - t_pred) * 1e3
            array, geometry, times = pred.array, pred.grid, pred.times_s
            model = self.model_info(req.predictor)
            initial_heading = pred.grid.yaw  # the ego's heading at t0: the prediction's frame

        av, parts = self._dimensions(req)
        t_pora = time.perf_counter()
        cands, ids = _candidate_arrays(req)
        try:
            sampled = sample_candidates(cands, np.asarray(times), ids, initial_heading)
        except CandidateSpanError as exc:
            raise RequestError(_candidate_field(req, exc.index), str(exc)) from None
        params = req.params
        cfg = PoraConfig(
            beta=self.default_beta if params.beta is None else params.beta,
            reaction_time_s=params.reaction_time_s,
            decel_mps2=params.decel_mps2,
            weighting=params.weighting,
            resolution_m=params.resolution_m,
        )
        out = pora(
            torch.as_tensor(array, device=self.device),
            geometry,
            sampled.position,
            sampled.velocity,
            sampled.heading,
            BoxGeometry(av[0], av[1], parts[0], parts[1]),
            cfg,
        )
        timing["pora"] = (time.perf_counter() - t_pora) * 1e3
        # Plain rows validated in one pydantic-core call: less than half the time of 128 model_construct calls.
        scores, steps = out.score.tolist(), out.peak_step.tolist()
        per_step, peak_xy, coverage = out.per_step.tolist(), out.peak_xy.tolist(), out.coverage.tolist()
        rows = [
            {
                "id": cid,
                "score": score,
                "per_step": per_step[i],
                "peak": {"step": k + 1, "t_s": times[k], "x": peak_xy[i][0], "y": peak_xy[i][1]} if score > 0 else None,
                "decision": decide(score, params.abort_threshold, params.brake_threshold),
                "coverage": coverage[i],
            }
            for i, (cid, score, k) in enumerate(zip(ids, scores, steps, strict=True))
        ]
        results = _RESULTS.validate_python(rows)
        best = ids[int(np.argmin(out.score))]
        timing["total"] = (time.perf_counter() - t_start) * 1e3
        return PoraResponse(request_id=req.request_id, model=model, results=results, best=best, timing_ms=timing)

    def _dimensions(self, req: PoraRequest) -> tuple[tuple[float, float], tuple[float, float]]:
        """(l_AV, w_AV), (l_max, w_min): given, or from the scene."""
        if req.av is not None:
            av = (req.av.length_m, req.av.width_m)
        else:
            assert req.scene is not None
            av = req.scene.ego.footprint
        if req.participants is not None:
            return av, (req.participants.max_length_m, req.participants.min_width_m)
        assert req.scene is not None
        others = req.scene.others
        if not others:
            # Nobody around: Phi and phi still need a size; the default vehicle is the neutral choice.
            return av, (4.6, 1.9)
        feet = [p.footprint for p in others]
        return av, (max(f[0] for f in feet), min(f[1] for f in feet))

    # ------------------------------------------------------------------ surrogates

    def surrogates(self, req: SurrogatesRequest, prediction: Prediction | None = None) -> SurrogatesResponse:
        t_start = time.perf_counter()
        timing: dict[str, float] = {}
        scene = req.scene
        arr = scene_arrays(scene)
        av_size = (req.av.length_m, req.av.width_m) if req.av else scene.ego.footprint
        cands, ids = _candidate_arrays(req)
        ego = arr.ego
        start = np.array([ego.x[0], ego.y[0], arr.ego_velocity[0], arr.ego_velocity[1]])
        h_s = req.horizon_s
        results = [SurrogateResult(id=cid) for cid in ids]
        metrics = set(req.metrics)

        if metrics & {"ttc1", "ttc2"}:
            t_ttc = time.perf_counter()
            for name, clock in (("ttc2", TTC2_CLOCK_S), ("ttc1", TTC1_CLOCK_S)):
                if name not in metrics:
                    continue
                tau = np.linspace(0.0, h_s, max(round(h_s / clock), 1) + 1)
                path = av_path_at(arr.t0, start, cands, arr.t0 + tau, float(ego.heading[0]))
                # A participant last seen before t0 is propagated from then (masked, not dropped).
                # TTC-2 extrapolates with acceleration and yaw rate; Hayward's TTC-1 at constant velocity.
                state = arr.others if name == "ttc2" else constant_velocity(arr.others)
                prop = propagate_ctra_each(state, arr.other_last_seen[:, None] + tau[None, :])
                if name == "ttc2":
                    vals = ttc2(
                        tau,
                        path.position,
                        path.heading,
                        av_size,
                        np.stack([prop.x, prop.y], -1),
                        prop.heading,
                        arr.other_lengths,
                        arr.other_widths,
                    )
                else:
                    vel = np.stack([prop.speed * np.cos(prop.heading), prop.speed * np.sin(prop.heading)], -1)
                    vals = ttc1(
                        tau,
                        path.position,
                        path.heading,
                        path.velocity,
                        av_size,
                        np.stack([prop.x, prop.y], -1),
                        prop.heading,
                        vel,
                        arr.other_lengths,
                        arr.other_widths,
                    )
                for r, v in zip(results, vals, strict=True):
                    status = "undefined" if np.isnan(v) else "ok"
                    setattr(r, name, ttc_value(float(v), status, h_s))
            timing["ttc"] = (time.perf_counter() - t_ttc) * 1e3

        model = self.model_info(req.predictor)
        if "density" in metrics:
            t_pred = time.perf_counter()
            pred = prediction or self.predict([scene], req.predictor)[0]
            timing["predict"] = (time.perf_counter() - t_pred) * 1e3
            t_den = time.perf_counter()
            # Density is scored at the heatmap times; beyond the candidate the AV holds its last velocity.
            path = av_path_at(arr.t0, start, cands, np.asarray(pred.times_s), float(ego.heading[0]))
            vals = density(
                torch.as_tensor(pred.array, device=self.device), pred.grid, path.position, path.heading, av_size
            )
            for r, v in zip(results, vals, strict=True):
                r.density = DensityValue(value=float(v))
            timing["density"] = (time.perf_counter() - t_den) * 1e3
        timing["total"] = (time.perf_counter() - t_start) * 1e3
        return SurrogatesResponse(request_id=req.request_id, model=model, results=results, timing_ms=timing)

    # ------------------------------------------------------------------ encoder

    def encode(self, scenes: Sequence[Scene], predictor: str | None = None) -> np.ndarray:
        model = self.predictor(predictor)
        return model.encode(scenes)
