"""The learned occupancy predictor served through the `Predictor` protocol.

Scene -> features (`service.occupancy.features`), kinematic prior and drivable channel
(`service.occupancy.context`) -> `OccupancyNet` -> sigmoid. The network predicts on the grid and
clock it was trained on (`ModelConfig`: K steps of dt on a rows x cols grid); a request for
other times is answered by linear interpolation between the trained steps (times up to K * dt),
and for another grid by bilinear resampling of the trained grid (cells outside it are 0).
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from service.contract.errors import RequestError
from service.contract.schemas import Scene
from service.occupancy.allocator import keep_freed_memory
from service.occupancy.context import PriorSource, drivable_channel, kinematic_prior_logits
from service.occupancy.features import SceneFeatures, collate, scene_features, trim_padding
from service.occupancy.grid import GridSpec
from service.occupancy.networks import ModelConfig, OccupancyNet
from service.occupancy.networks.model import feature_tensors, prior_logits
from service.occupancy.scene_arrays import scene_arrays, scene_tracks

__all__ = ["EncoderHandover", "LearnedPredictor", "model_grid"]

log = logging.getLogger(__name__)


def model_grid(cfg: ModelConfig) -> GridSpec:
    return GridSpec(cfg.resolution_m, cfg.rows, cfg.cols, cfg.x_min, cfg.y_min)


class LearnedPredictor:
    """An `OccupancyNet` with its config; `manifest` is the store's record when loaded from there."""

    def __init__(
        self,
        net: OccupancyNet,
        name: str = "learned",
        version: str = "dev",
        device: str = "cpu",
        manifest: dict[str, Any] | None = None,
        prior_source: PriorSource | None = None,
    ):
        if net.cfg.prior == "fitted" and prior_source is None:
            raise ValueError("a model on the fitted prior needs its prior_source (stored.load_predictor resolves it)")
        keep_freed_memory()  # per-request arrays would otherwise be paged in afresh each time
        self.net = net.to(device).eval()
        if torch.device(device).type == "cpu":
            # oneDNN's faster layout on both CPUs measured so far (docs/model.md, Speed); the same
            # numbers to float32 rounding (tests/occupancy/test_decoder_layout.py).
            self.net.generator.use_channels_last()
            log.info("decoder layout: channels-last")
        self.cfg: ModelConfig = net.cfg
        self.name = name
        self.version = version
        self.device = torch.device(device)
        self.manifest = manifest or {}
        self._prior_lut: np.ndarray | None = None
        self.prior_source = prior_source if net.cfg.prior == "fitted" else None
        self._handover = EncoderHandover()

    @property
    def has_encoder(self) -> bool:
        return True

    def _inputs(self, scenes: Sequence[Scene]) -> tuple[tuple[torch.Tensor, ...], torch.Tensor, torch.Tensor]:
        feats, prior, drivable = self._context(scenes)
        return self._tensors(feats), prior, drivable

    def _context(self, scenes: Sequence[Scene]) -> tuple[list[SceneFeatures], torch.Tensor, torch.Tensor]:
        """Per scene: the encoder's features; for the batch: the prior's logits and the drivable channel."""
        cfg = self.cfg
        grid = model_grid(cfg)
        times = [(k + 1) * cfg.dt_s for k in range(cfg.steps)]
        shape = (len(scenes), cfg.steps, cfg.rows, cfg.cols)
        # The prior's logits straight from its heatmaps (kinematic or fitted): quantised as the dataset cache
        # stores them, looked up in the 256-level table, written in place (context.kinematic_prior_logits).
        logits = np.empty(shape, dtype=np.float32) if cfg.uses_prior else None
        feats, drivable = [], []
        for b, sc in enumerate(scenes):
            # The scene is read and fitted once; features, prior and raster share that.
            tracks = scene_tracks(sc)
            arrays = scene_arrays(sc, tracks)
            frame = (float(arrays.ego.x[0]), float(arrays.ego.y[0]), float(arrays.ego.heading[0]))
            feats.append(scene_features(sc, cfg.features, tracks, frame))
            if logits is not None:
                kinematic_prior_logits(
                    sc, grid, times, self._prior_table(), logits[b], arrays=arrays, source=self.prior_source
                )
            drivable.append(drivable_channel(sc, grid, arrays))
        if logits is not None:
            prior = torch.from_numpy(logits).to(self.device)
        else:
            prior = prior_logits(None, shape, cfg.prior_logit_clip).to(self.device)
        return feats, prior, torch.as_tensor(np.stack(drivable), device=self.device)

    def _prior_table(self) -> np.ndarray:
        """`prior_logits` of each of the 256 quantised levels: a lookup instead of a logit per cell."""
        if self._prior_lut is None:
            levels = torch.arange(256, dtype=torch.uint8)
            self._prior_lut = prior_logits(levels, (256,), self.cfg.prior_logit_clip).numpy()
        return self._prior_lut

    def predict_trained(self, scenes: Sequence[Scene]) -> np.ndarray:
        """[B, K, rows, cols] on the trained grid and clock."""
        if not scenes:
            return np.zeros((0, self.cfg.steps, self.cfg.rows, self.cfg.cols), np.float32)
        feats, prior, drivable = self._context(scenes)
        with torch.inference_mode():
            out = torch.sigmoid(self.net.generator(self._latent_maps(feats), prior, drivable))
        return out.float().cpu().numpy()

    def _tensors(self, feats: Sequence[SceneFeatures]) -> tuple[torch.Tensor, ...]:
        """The batch's encoder inputs, cut after the last real participant and polyline of any scene in it.

        Features are padded to the config's maxima (64 participants, 128 polylines), and padding is
        masked out of every attention and pooling (the outputs do not depend on it; tested), so the
        cut changes only the work, and the numbers by float rounding (~1e-6): the encoder on the
        `/pora` bench scene, which has no map, a quarter less (docs/model.md).
        """
        return feature_tensors(trim_padding(collate(feats)), self.device)

    def _latent_maps(self, feats: list[SceneFeatures]) -> torch.Tensor:
        """z [B, K, C, hw, hw]: the encoder's, or what `encode` handed over for the same features."""
        handed = self._handover.take_all(feats)
        todo = [i for i, z in enumerate(handed) if z is None]
        if len(todo) == len(feats):
            z, _ = self.net.encoder(*self._tensors(feats))
            return z
        if todo:
            fresh, _ = self.net.encoder(*self._tensors([feats[i] for i in todo]))
            for j, i in enumerate(todo):
                handed[i] = fresh[j]
        return torch.stack([z for z in handed if z is not None])

    def predict(self, scenes: Sequence[Scene], grid: GridSpec, times_s: Sequence[float]) -> np.ndarray:
        cfg = self.cfg
        h = self.predict_trained(scenes)
        h = self._at_times(h, times_s)
        mg = model_grid(cfg)
        same = (grid.resolution_m, grid.rows, grid.cols, grid.x_min, grid.y_min) == (
            mg.resolution_m,
            mg.rows,
            mg.cols,
            mg.x_min,
            mg.y_min,
        )
        return h if same else _resample(h, mg, grid)

    def _at_times(self, h: np.ndarray, times_s: Sequence[float]) -> np.ndarray:
        cfg = self.cfg
        trained = np.array([(k + 1) * cfg.dt_s for k in range(cfg.steps)])
        t = np.asarray(times_s, dtype=np.float64)
        if t.size == trained.size and np.allclose(t, trained):
            return h
        if (t <= 0).any() or (t > trained[-1] + 1e-9).any():
            raise RequestError(
                "steps",
                f"the learned model predicts {cfg.steps} steps of {cfg.dt_s} s: times must lie "
                f"in (0, {trained[-1]}] s after t0",
            )
        # The occupancy at t < dt is taken as the first step's (no heatmap at t0 exists).
        pos = np.clip(np.interp(t, trained, np.arange(cfg.steps)), 0, cfg.steps - 1)
        lo = np.floor(pos).astype(int)
        hi = np.minimum(lo + 1, cfg.steps - 1)
        w = (pos - lo)[None, :, None, None].astype(np.float32)
        return (1 - w) * h[:, lo] + w * h[:, hi]

    def encode(self, scenes: Sequence[Scene]) -> np.ndarray:
        feats = [scene_features(sc, self.cfg.features) for sc in scenes]
        with torch.inference_mode():
            z, latent = self.net.latents(self._tensors(feats))
            for f, z_i in zip(feats, z, strict=True):
                self._handover.put(f, z_i.clone())
            return latent.float().cpu().numpy()


class EncoderHandover:
    """The encoder's z of the last few `/encode` scenes, each taken (once) by a prediction of the same scene.

    An RL controller asks `/encode` for its observation of a state, then `/pora` or `/surrogates`
    for the next step's reward on that very state: without this the encoder ran twice on it (a
    sixth of a learned predict; docs/model.md). Keyed by the exact feature bytes the encoder
    reads, so a hit is the encoder's own output for those inputs. A prediction takes its entry
    and stores nothing: repeated predictions of one scene still run the encoder each time, and
    an empty hand-over (no `/encode` traffic) costs nothing to look up.
    """

    def __init__(self, maxsize: int = 8):
        self.maxsize = maxsize
        self._data: OrderedDict[bytes, torch.Tensor] = OrderedDict()
        self._lock = threading.Lock()

    @staticmethod
    def key(f: SceneFeatures) -> bytes:
        # The arrays have fixed shapes (features are padded to the config's maxima), so bytes alone identify them.
        return b"".join(np.ascontiguousarray(getattr(f, n)).tobytes() for n in _FEATURE_NAMES)

    def put(self, f: SceneFeatures, z: torch.Tensor) -> None:
        k = self.key(f)
        with self._lock:
            self._data[k] = z
            self._data.move_to_end(k)
            while len(self._data) > self.maxsize:
                self._data.popitem(last=False)

    def take_all(self, feats: Sequence[SceneFeatures]) -> list[torch.Tensor | None]:
        with self._lock:
            if not self._data:
                return [None] * len(feats)
            return [self._data.pop(self.key(f), None) for f in feats]

    def __len__(self) -> int:
        return len(self._data)


_FEATURE_NAMES = ("ego", "ego_mask", "agents", "agent_mask", "polylines", "polyline_mask")


def _resample(h: np.ndarray, src: GridSpec, dst: GridSpec) -> np.ndarray:
    """Bilinear resampling between two grids in the same frame; cells outside `src` are 0."""
    xs, ys = dst.cell_centres_frame()
    gx = (xs - src.x_min) / (src.cols * src.resolution_m) * 2 - 1
    gy = (ys - src.y_min) / (src.rows * src.resolution_m) * 2 - 1
    gyy, gxx = np.meshgrid(gy, gx, indexing="ij")
    grid = torch.as_tensor(np.stack([gxx, gyy], -1), dtype=torch.float32)[None]
    b, k = h.shape[:2]
    t = torch.as_tensor(h).reshape(b * k, 1, src.rows, src.cols)
    out = F.grid_sample(t, grid.expand(b * k, -1, -1, -1), mode="bilinear", padding_mode="zeros", align_corners=False)
    return out.reshape(b, k, dst.rows, dst.cols).numpy()
