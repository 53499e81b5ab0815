"""Off-screen frames of the highway scenario with highway-env's own graphics (lanes, vehicles).

The road is ``RoadNetwork.straight_road_network``'s (the network the traffic port follows);
positions arrive in the road frame (y to the left) and are drawn in highway-env's world frame
(``y_hw = -y``), so lane 0 is the top one, as in highway-env's own highway scenes.
"""

from __future__ import annotations

import os

# "offscreen" keeps pygame from opening a window; under "dummy" highway-env's drawing gives black frames.
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import numpy as np
import pygame
from highway_env.road.graphics import LaneGraphics, WorldSurface
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.graphics import VehicleGraphics
from highway_env.vehicle.kinematics import Vehicle

from .sim import HighwayConfig

PREDICTION_COLOR = (255, 150, 0)
BACKGROUND = (100, 100, 100)
OBSERVED_COLOR = VehicleGraphics.BLUE
UNOBSERVED_COLOR = VehicleGraphics.GREY if hasattr(VehicleGraphics, "GREY") else (150, 150, 150)


def build_road_network(cfg: HighwayConfig) -> RoadNetwork:
    """The scenario's straight road as highway-env builds it for its own highway (``StraightLane``s)."""
    g = cfg.road_geometry
    return RoadNetwork.straight_road_network(lanes=g.n_lanes, start=0.0, length=g.length, speed_limit=g.speed_limit)


class HighwayRenderer:
    """Draws the ego, the other vehicles (blue: observed, grey: not) and the predicted futures.

    width/height in pixels, scaling in pixels per metre; the camera follows the ego, which sits at
    ``ego_screen_fraction`` of the width, the road centred vertically.
    """

    def __init__(self, cfg: HighwayConfig, width: int = 1000, height: int = 200, scaling: float = 5.5,
                 ego_screen_fraction: float = 0.3) -> None:
        pygame.font.init()
        self.cfg = cfg
        self.width, self.height = int(width), int(height)
        self.network = build_road_network(cfg)
        size = (self.width, self.height)
        self.surface = WorldSurface(size, 0, pygame.Surface(size))
        self.surface.scaling = scaling
        self.surface.centering_position = [ego_screen_fraction, 0.5]
        self.font = pygame.font.Font(None, 20)
        self._ego = Vehicle(None, np.zeros(2), 0.0, 0.0)
        self._ego.color = VehicleGraphics.EGO_COLOR
        self._other = Vehicle(None, np.zeros(2), 0.0, 0.0)

    def _hw(self, xy: np.ndarray) -> np.ndarray:
        out = np.array(xy, dtype=np.float64, copy=True)
        out[..., 1] *= -1.0
        return out

    def pixels(self, xy: np.ndarray) -> np.ndarray:
        """Road-frame points [..., 2] (m) -> [..., 2] int pixel (column, row) for the current camera."""
        return ((self._hw(xy) - self.surface.origin) * self.surface.scaling).astype(np.int64)

    def frame(self, ego_x: float, ego_v: float, agents: np.ndarray, predictions: np.ndarray | None = None,
              mask: np.ndarray | None = None, text: str = "") -> np.ndarray:
        """One frame. ego_x: front bumper (m); agents [M, 2] vehicle centres (road frame, m);
        predictions [M, K, T, 2] or None; mask [M] bool or None. Returns [H, W, 3] uint8 RGB."""
        agents = np.asarray(agents, dtype=np.float64).reshape(-1, 2)
        mask = np.ones(len(agents), bool) if mask is None else np.asarray(mask).astype(bool).reshape(-1)
        c, s = self.cfg, self.surface
        ego_center = np.array([ego_x - 0.5 * c.ego_length, c.lane_center])
        g = c.road_geometry
        s.move_display_window_to(self._hw(np.array([ego_center[0], -0.5 * (g.n_lanes - 1) * g.lane_width])))
        s.fill(BACKGROUND)
        for tos in self.network.graph.values():
            for lanes in tos.values():
                for lane in lanes:
                    LaneGraphics.display(lane, s)
        if predictions is not None:
            preds = np.asarray(predictions, dtype=np.float64)
            if preds.ndim != 4 or preds.shape[0] != agents.shape[0] or preds.shape[-1] != 2:
                raise ValueError(f"predictions must be [M, K, T, 2] with M={agents.shape[0]}, got {preds.shape}")
            overlay = pygame.Surface((self.width, self.height), pygame.SRCALPHA)
            for i in np.flatnonzero(mask):
                start = np.broadcast_to(agents[i], (preds.shape[1], 1, 2))
                for line in self.pixels(np.concatenate([start, preds[i]], axis=1)).tolist():
                    pygame.draw.lines(overlay, (*PREDICTION_COLOR, 170), False, line, 2)
            s.blit(overlay, (0, 0))
        visible = np.abs(agents[:, 0] - ego_center[0]) < self.width / s.scaling
        for i in np.flatnonzero(visible):
            self._other.position = self._hw(agents[i])
            self._other.color = OBSERVED_COLOR if mask[i] else UNOBSERVED_COLOR
            VehicleGraphics.display(self._other, s, offscreen=True)
        self._ego.position = self._hw(ego_center)
        self._ego.speed = float(ego_v)
        VehicleGraphics.display(self._ego, s, offscreen=True)
        lines = ([text] if text else []) + [f"ego {ego_v:4.1f} m/s"]
        for row, line in enumerate(lines):
            img = self.font.render(line, True, (10, 10, 10), (255, 255, 255))
            s.blit(img, (6, 6 + row * (img.get_height() + 2)))
        data = pygame.surfarray.array3d(s)  # [W, H, 3]
        return np.ascontiguousarray(np.moveaxis(data, 0, 1), dtype=np.uint8)


__all__ = ["HighwayRenderer", "build_road_network"]
