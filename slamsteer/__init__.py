"""slamsteer: self-supervised steering from stereo visual odometry.

Layers (DESIGN.md section 6): ``geometry`` and ``io`` at the bottom; ``sim`` (the world) and the
SLAM core (``vo``, ``mapping``, ``labels``) beside each other, never importing one another;
``learn`` and ``cli`` on top.
"""

import os as _os
import sys as _sys

__version__ = "0.1.0"

# torch's OpenMP threads spin-wait by default, which on a shared or loaded CPU costs several
# times the CPU for the same result (slamsteer.learn.runtime); libgomp reads this once, when
# torch loads, so it only helps if torch was not imported first. An explicit setting wins.
if "torch" not in _sys.modules:
    _os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
