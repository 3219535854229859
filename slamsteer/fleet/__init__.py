"""Fleet scale: the per-run stages (recording, VO of a run, relocalization of a run into a fixed
base map, label images of a run) as tasks over files, on this process or on a Ray cluster
(``--ray ADDRESS`` of ``record``, ``build-map``, ``relocalize`` and ``labels``); the steps that
need every run (the multi-session graph, the reference choice, the label table) run once in the
driver from what the tasks wrote, streamed one run at a time (:mod:`slamsteer.fleet.merge`).
See :mod:`slamsteer.fleet.pipeline`."""

from slamsteer.fleet.executor import LocalExecutor, Outcome, RayExecutor, make_executor
from slamsteer.fleet.pipeline import (
    build_map_fleet,
    densify_fleet,
    label_images_fleet,
    record_fleet,
    relocalize_fleet,
)

__all__ = [
    "LocalExecutor",
    "Outcome",
    "RayExecutor",
    "build_map_fleet",
    "densify_fleet",
    "label_images_fleet",
    "make_executor",
    "record_fleet",
    "relocalize_fleet",
]
