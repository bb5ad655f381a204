"""Driving metrics (CARLA leaderboard 1.0 rules) and the geometry they need."""
from bevkit.metrics.driving import (PENALTY, SCORER_VERSION, TERMINATIONS, DrivingResult, DrivingScorer,
                                    Infraction, MetricsConfig)
from bevkit.metrics.geometry import (box_corners, boxes_overlap, point_segment_distance,
                                     project_to_polyline, segments_intersect)

__all__ = [
    "PENALTY", "SCORER_VERSION", "TERMINATIONS", "DrivingResult", "DrivingScorer", "Infraction", "MetricsConfig",
    "box_corners", "boxes_overlap", "point_segment_distance", "project_to_polyline",
    "segments_intersect",
]
