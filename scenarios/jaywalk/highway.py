"""The jaywalking road in highway-env: lanes, off-screen rendering, GIFs.

Everything is built from :class:`~scenarios.jaywalk.geometry.RoadGeometry`, so the
picture cannot disagree with the simulation.

Frame mapping (the only place it is defined: :func:`to_highway` / :func:`from_highway`):
our road frame has y to the *left* of travel; highway-env's world frame is drawn with
y pointing *down* the screen, i.e. to the *right* of a vehicle driving towards +x.
We map ``x_hw = x`` and ``y_hw = -y``, so the ego drives left-to-right, the oncoming
lane and the left sidewalk appear above it, and highway-env's lane index 0 is the
topmost (our left) lane as in its own highway scenes.
"""

from __future__ import annotations

import functools
import os
from typing import Sequence

# "offscreen" keeps pygame from opening a window; "dummy" would also work for plain
# surfaces, but highway-env's own EnvViewer disables drawing under it (black frames).
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import numpy as np
import pygame
from highway_env.road.graphics import LaneGraphics, WorldSurface
from highway_env.road.lane import LineType, StraightLane
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.graphics import VehicleGraphics
from highway_env.vehicle.kinematics import Vehicle

from .geometry import DEFAULT_GEOMETRY, RoadGeometry

# Network node names. Driving lanes share one edge (index 0 = left/oncoming lane,
# index 1 = right/ego lane); each sidewalk has its own edge so that highway-env does
# not treat a sidewalk as a lane one could change into.
ROAD = ("road:start", "road:end")
SIDEWALK_LEFT = ("sidewalk_left:start", "sidewalk_left:end")
SIDEWALK_RIGHT = ("sidewalk_right:start", "sidewalk_right:end")
EGO_LANE_INDEX = (*ROAD, 1)
ONCOMING_LANE_INDEX = (*ROAD, 0)


def to_highway(xy: np.ndarray) -> np.ndarray:
    """Road frame (y left of travel) -> highway-env world frame (y down the screen).

    xy: [..., 2] metres. Returns [..., 2] float64 metres.
    """
    out = np.array(xy, dtype=np.float64, copy=True)
    out[..., 1] *= -1.0
    return out


def from_highway(xy_hw: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_highway`. xy_hw: [..., 2] -> [..., 2] float64 metres."""
    return to_highway(xy_hw)  # the mapping is an involution


def _lane(geo: RoadGeometry, y_center: float, width: float, line_types: Sequence[LineType]) -> StraightLane:
    """A straight lane along +x over the modelled road, centred at our ``y_center``."""
    start = to_highway(np.array([geo.x_min, y_center]))
    end = to_highway(np.array([geo.x_max, y_center]))
    return StraightLane(start, end, width=width, line_types=tuple(line_types), speed_limit=geo.speed_limit)


def build_road_network(geo: RoadGeometry = DEFAULT_GEOMETRY) -> RoadNetwork:
    """The jaywalking road as highway-env ``StraightLane``s from ``x_min`` to ``x_max``.

    Driving lanes on edge :data:`ROAD` (index 0: left/oncoming lane at y = 1.5 lane
    widths, index 1: right/ego lane at y = 0.5 lane widths); sidewalks on edges
    :data:`SIDEWALK_LEFT` / :data:`SIDEWALK_RIGHT`, ``sidewalk_width`` wide.
    """
    net = RoadNetwork()
    none, striped, solid = LineType.NONE, LineType.STRIPED, LineType.CONTINUOUS_LINE
    # highway-env line_types are (side at lateral -w/2, side at +w/2); with y_hw = -y the
    # first is the side to our left.
    assert geo.n_lanes == 2, "the jaywalking road has exactly two driving lanes"
    net.add_lane(*ROAD, _lane(geo, 1.5 * geo.lane_width, geo.lane_width, (solid, striped)))
    net.add_lane(*ROAD, _lane(geo, geo.ego_lane_center, geo.lane_width, (none, solid)))
    half = 0.5 * geo.sidewalk_width
    net.add_lane(*SIDEWALK_LEFT, _lane(geo, geo.y_curb_left + half, geo.sidewalk_width, (none, none)))
    net.add_lane(*SIDEWALK_RIGHT, _lane(geo, geo.y_curb_right - half, geo.sidewalk_width, (none, none)))
    return net


@functools.lru_cache(maxsize=None)
def ego_vehicle_class(geo: RoadGeometry = DEFAULT_GEOMETRY) -> type[Vehicle]:
    """A highway-env ``Vehicle`` subclass with the ego's footprint (LENGTH/WIDTH are class attributes there)."""
    return type("JaywalkEgo", (Vehicle,), {"LENGTH": geo.ego_length, "WIDTH": geo.ego_width})


def ego_center(geo: RoadGeometry, ego_x: float) -> np.ndarray:
    """Our-frame centre of the ego footprint from its front-bumper x. Returns [2] metres."""
    return np.array([ego_x - 0.5 * geo.ego_length, geo.ego_lane_center])


# Colours (RGB).
BACKGROUND = (90, 80, 70)
ROAD_COLOR = WorldSurface.GREY
SIDEWALK_COLOR = (200, 195, 175)
SHOP_COLORS = ((176, 126, 96), (150, 116, 150), (112, 146, 176), (150, 170, 110))
DOOR_COLOR = (55, 40, 30)
EGO_COLOR = VehicleGraphics.EGO_COLOR  # (50, 200, 0)
PED_WALK = (40, 90, 230)
PED_ON_ROAD = (230, 40, 40)
PED_UNOBSERVED = (150, 150, 150)
PREDICTION_COLOR = (255, 150, 0)
GOAL_COLOR = (255, 255, 255)


class JaywalkRenderer:
    """Off-screen frames of the jaywalking scene with highway-env's drawing code.

    width/height in pixels, scaling in pixels per metre; the camera follows the ego,
    which sits at ``ego_screen_fraction`` of the width, the road centred vertically.
    """

    def __init__(self, geo: RoadGeometry = DEFAULT_GEOMETRY, width: int = 960, height: int = 240,
                 scaling: float = 8.0, ego_screen_fraction: float = 0.25, shop_depth: float = 6.0) -> None:
        pygame.font.init()
        self.geo = geo
        self.width, self.height = int(width), int(height)
        self.shop_depth = shop_depth  # [m] how far the drawn shops extend beyond the sidewalks
        self.network = build_road_network(geo)
        size = (self.width, self.height)
        self.surface = WorldSurface(size, 0, pygame.Surface(size))  # as highway-env's EnvViewer
        self.surface.scaling = scaling
        self.surface.centering_position = [ego_screen_fraction, 0.5]
        self.font = pygame.font.Font(None, 20)
        self._ego = ego_vehicle_class(geo)(None, np.zeros(2), 0.0, 0.0)
        self._ego.color = EGO_COLOR

    # -- coordinates -------------------------------------------------------------
    def look_at(self, ego_x: float) -> None:
        """Move the camera to the ego (x) and the middle of the road (y)."""
        center = np.array([ego_center(self.geo, ego_x)[0], 0.5 * self.geo.road_width])
        self.surface.move_display_window_to(to_highway(center))

    def pixel(self, xy: np.ndarray) -> tuple[int, int]:
        """Our-frame point [2] (m) -> (column, row) pixel for the current camera."""
        return self.surface.vec2pix(to_highway(np.asarray(xy)))

    def pixels(self, xy: np.ndarray) -> np.ndarray:
        """Vectorised :meth:`pixel`: [..., 2] metres -> [..., 2] int (column, row), same truncation."""
        rel = (to_highway(xy) - self.surface.origin) * self.surface.scaling
        return rel.astype(np.int64)

    # -- drawing -----------------------------------------------------------------
    def _rect(self, x0: float, x1: float, y0: float, y1: float, color: tuple[int, int, int]) -> None:
        """Axis-aligned rectangle given in our frame."""
        c0, r0 = self.pixel(np.array([x0, max(y0, y1)]))
        c1, r1 = self.pixel(np.array([x1, min(y0, y1)]))
        pygame.draw.rect(self.surface, color, pygame.Rect(c0, r0, max(c1 - c0, 1), max(r1 - r0, 1)))

    def _draw_road(self) -> None:
        s = self.surface
        s.fill(BACKGROUND)
        for _from, tos in self.network.graph.items():
            for _to, lanes in tos.items():
                color = ROAD_COLOR if (_from, _to) == ROAD else SIDEWALK_COLOR
                for lane in lanes:
                    LaneGraphics.draw_ground(lane, s, color, 0.5 * lane.width)
        self._draw_shops()
        for tos in self.network.graph.values():
            for lanes in tos.values():
                for lane in lanes:
                    LaneGraphics.display(lane, s)
        g = self.geo
        # Goal line across the driving lanes.
        self._rect(g.route_length - 0.25, g.route_length + 0.25, g.y_curb_right, g.y_curb_left, GOAL_COLOR)

    def _draw_shops(self) -> None:
        g, half = self.geo, 0.5 * self.geo.shop_spacing
        visible_x = (self.surface.origin[0] - half, self.surface.origin[0] + self.width / self.surface.scaling + half)
        for i, door in enumerate(g.shop_doors().tolist()):
            if not visible_x[0] <= door <= visible_x[1]:
                continue
            color = SHOP_COLORS[i % len(SHOP_COLORS)]
            x0, x1 = door - half + 0.5, door + half - 0.5
            for edge, outward in ((g.y_building_left, 1.0), (g.y_building_right, -1.0)):
                self._rect(x0, x1, edge, edge + outward * self.shop_depth, color)
                self._rect(door - 0.75, door + 0.75, edge, edge + outward * 0.6, DOOR_COLOR)

    def _draw_predictions(self, pedestrians: np.ndarray, predictions: np.ndarray, mask: np.ndarray | None) -> None:
        overlay = pygame.Surface((self.width, self.height), pygame.SRCALPHA)
        rgba = (*PREDICTION_COLOR, 170)
        m, k = predictions.shape[:2]
        for i in range(m):
            if mask is not None and not mask[i]:
                continue
            start = np.broadcast_to(pedestrians[i], (k, 1, 2))
            pix = self.pixels(np.concatenate([start, predictions[i]], axis=1)).tolist()  # [K, T+1, 2]
            for line in pix:
                pygame.draw.lines(overlay, rgba, False, line, 2)
        self.surface.blit(overlay, (0, 0))

    def _draw_pedestrians(self, pedestrians: np.ndarray, mask: np.ndarray | None) -> None:
        g = self.geo
        radius = max(self.surface.pix(g.pedestrian_radius), 3)  # [px] stay visible when zoomed out
        centers = self.pixels(pedestrians).tolist()
        for i, p in enumerate(pedestrians):
            if mask is not None and not mask[i]:
                color = PED_UNOBSERVED
            elif g.y_curb_right < p[1] < g.y_curb_left:
                color = PED_ON_ROAD
            else:
                color = PED_WALK
            center = centers[i]
            pygame.draw.circle(self.surface, color, center, radius)
            pygame.draw.circle(self.surface, (20, 20, 20), center, radius, 1)

    def _draw_text(self, text: str) -> None:
        for row, line in enumerate(text.splitlines()):
            img = self.font.render(line, True, (10, 10, 10), (255, 255, 255))
            self.surface.blit(img, (6, 6 + row * (img.get_height() + 2)))

    def frame(self, ego_x: float, ego_v: float, pedestrians: np.ndarray, predictions: np.ndarray | None = None,
              mask: np.ndarray | None = None, text: str = "") -> np.ndarray:
        """One frame.

        ego_x: front-bumper x (m); ego_v: speed (m/s), written beside the ego;
        pedestrians: [M, 2] our-frame positions (m); predictions: [M, K, T, 2] or None;
        mask: [M] bool (unobserved pedestrians grey, their predictions hidden) or None.
        Returns [H, W, 3] uint8 RGB.
        """
        pedestrians = np.asarray(pedestrians, dtype=np.float64).reshape(-1, 2)
        mask = None if mask is None else np.asarray(mask).astype(bool).reshape(-1)
        self.look_at(ego_x)
        self._draw_road()
        if predictions is not None:
            preds = np.asarray(predictions, dtype=np.float64)
            if preds.ndim != 4 or preds.shape[0] != pedestrians.shape[0] or preds.shape[-1] != 2:
                raise ValueError(f"predictions must be [M, K, T, 2] with M={pedestrians.shape[0]}, got {preds.shape}")
            self._draw_predictions(pedestrians, preds, mask)
        self._draw_pedestrians(pedestrians, mask)
        self._ego.position = to_highway(ego_center(self.geo, ego_x))
        self._ego.speed = float(ego_v)
        VehicleGraphics.display(self._ego, self.surface, offscreen=True)
        label = self.font.render(f"{ego_v:4.1f} m/s", True, (255, 255, 255))
        col, row = self.pixel(np.array([ego_x - self.geo.ego_length, self.geo.y_curb_right]))
        self.surface.blit(label, (col, row + 2))
        if text:
            self._draw_text(text)
        data = pygame.surfarray.array3d(self.surface)  # [W, H, 3]
        return np.ascontiguousarray(np.moveaxis(data, 0, 1), dtype=np.uint8)


__all__ = ["build_road_network", "to_highway", "from_highway", "ego_vehicle_class", "ego_center", "JaywalkRenderer",
           "ROAD", "SIDEWALK_LEFT", "SIDEWALK_RIGHT", "EGO_LANE_INDEX", "ONCOMING_LANE_INDEX"]
