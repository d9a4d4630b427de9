"""Study protocols, scenes and grasp configurations, the synthetic operator model, and the
writers that record a run as MCAP / ROS 1 bag / ROS 2 bag."""

from __future__ import annotations

from preshape.datasets.errors import DatasetError
from preshape.datasets.scene import Grasp, Scene, SceneObject, load_scene
from preshape.datasets.study import Study, TrialSpec, load_study

__all__ = [
    "DatasetError",
    "Grasp",
    "Scene",
    "SceneObject",
    "Study",
    "TrialSpec",
    "load_scene",
    "load_study",
]
