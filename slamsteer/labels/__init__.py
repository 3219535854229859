"""slamsteer.labels: steering labels from poses (DESIGN.md section 3).

- the reference run (the centermost) is the map's choice:
  :func:`slamsteer.mapping.reference.choose_reference` (``dict[name, (N, 4, 4) world_from_cam]``
  -> ``(name, table)``), imported downward;
- :func:`slamsteer.labels.label.label_runs` - fixed-dx pairs, local frame, dy to the reference,
  steering ``atan(alpha dy)`` and command of every frame of every run;
- :func:`slamsteer.labels.dataset.build_dataset` - the runner behind ``slamsteer labels``.

Walls: reads image sequences and files only; never imports the simulator, torch or rerun.
"""

from slamsteer.labels.config import LabelConfig
from slamsteer.labels.label import RunLabels, label_runs

__all__ = ["LabelConfig", "RunLabels", "label_runs"]
