"""Road geometry of the jaywalking scenario, defined once.

Road frame: x along the ego's direction of travel, y to the left, metres. The right
curb is at ``y = 0``; lanes and sidewalks stack towards +y::

    y_building_left  ─────────────── shops (left)
                      left sidewalk
    y_curb_left      ───────────────
                      left lane (oncoming, empty)
                      right lane  <- ego drives here, +x
    y = 0 (curb)     ───────────────
                      right sidewalk
    y_building_right ─────────────── shops (right)

The simulation, the planners' ``RoadSpec`` and the highway-env rendering all read
this one object, so they cannot disagree.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class RoadGeometry:
    """Straight two-lane road with a sidewalk and a row of shops on each side."""

    lane_width: float = 3.5  # [m]
    n_lanes: int = 2
    sidewalk_width: float = 4.0  # [m]
    route_length: float = 200.0  # [m] the ego succeeds after this distance
    x_min: float = -30.0  # [m] start of the modelled road (behind the ego's start)
    x_max: float = 270.0  # [m] end of the modelled road (beyond the goal)
    shop_spacing: float = 15.0  # [m] distance between shop doors along each outer edge
    shop_offset: float = 5.0  # [m] x of the first shop door
    ego_length: float = 4.5  # [m]
    ego_width: float = 1.8  # [m]
    pedestrian_radius: float = 0.3  # [m]
    speed_limit: float = 20.1168  # [m/s] 45 mph
    dt: float = 0.1  # [s] 10 Hz

    @property
    def road_width(self) -> float:
        return self.lane_width * self.n_lanes  # [m]

    @property
    def y_curb_right(self) -> float:
        return 0.0

    @property
    def y_curb_left(self) -> float:
        return self.road_width

    @property
    def y_building_right(self) -> float:
        return -self.sidewalk_width

    @property
    def y_building_left(self) -> float:
        return self.road_width + self.sidewalk_width

    @property
    def ego_lane_center(self) -> float:
        return 0.5 * self.lane_width  # [m] the right lane

    @property
    def ego_band(self) -> tuple[float, float]:
        """Lateral extent of the ego footprint, [m]."""
        half = 0.5 * self.ego_width
        return self.ego_lane_center - half, self.ego_lane_center + half

    def shop_doors(self) -> Tensor:
        """Shop door x positions along each outer edge, [S] metres (same on both sides)."""
        return torch.arange(self.x_min + self.shop_offset, self.x_max, self.shop_spacing)

    def sidewalk_bounds(self, side: Tensor) -> tuple[Tensor, Tensor]:
        """Walkable y-interval of a sidewalk, keeping a pedestrian's radius off its edges.

        side: [...] int, 0 = right sidewalk, 1 = left sidewalk. Returns (y_lo, y_hi) [...].
        """
        r = self.pedestrian_radius
        lo = torch.where(side == 0, torch.full_like(side, self.y_building_right + r, dtype=torch.float32),
                         torch.full_like(side, self.y_curb_left + r, dtype=torch.float32))
        hi = torch.where(side == 0, torch.full_like(side, self.y_curb_right - r, dtype=torch.float32),
                         torch.full_like(side, self.y_building_left - r, dtype=torch.float32))
        return lo, hi


DEFAULT_GEOMETRY = RoadGeometry()
