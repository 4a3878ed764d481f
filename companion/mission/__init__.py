"""Mission files: the schema, YAML loading and validation, the random obstacle generator."""

from companion.errors import MissionError
from companion.mission.loader import load_mission, parse_mission
from companion.mission.obstacles import generate_balls
from companion.mission.schema import (
    Ball,
    Escape,
    Formation,
    Gains,
    Graph,
    Limits,
    Mission,
    Origin,
    Slot,
    Tolerances,
    Vehicle,
)

__all__ = [
    "Ball",
    "Escape",
    "Formation",
    "Gains",
    "Graph",
    "Limits",
    "Mission",
    "MissionError",
    "Origin",
    "Slot",
    "Tolerances",
    "Vehicle",
    "generate_balls",
    "load_mission",
    "parse_mission",
]
