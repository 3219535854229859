"""slamsteer.labels: steering labels from poses (DESIGN.md section 3).

- :func:`slamsteer.labels.reference.choose_reference` - the centermost run of several
  trajectories (``dict[name, (N, 4, 4) world_from_cam]`` -> ``(name, table)``);
- :func:`slamsteer.labels.label.label_runs` - fixed-dx pairs, local frame, dy to the reference,
  steering ``atan(alpha dy)`` and command of every frame of every run;
- :func:`slamsteer.labels.dataset.build_dataset` - the runner behind ``slamsteer labels``.

Walls: reads image sequences and files only; never imports the simulator, torch or rerun.
"""

from slamsteer.labels.config import LabelConfig
from slamsteer.labels.label import RunLabels, label_runs
from slamsteer.labels.reference import choose_reference

__all__ = ["LabelConfig", "RunLabels", "choose_reference", "label_runs"]
