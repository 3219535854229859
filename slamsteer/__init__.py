"""slamsteer: self-supervised steering from stereo visual odometry.

Layers (DESIGN.md section 6): ``geometry`` and ``io`` at the bottom; ``sim`` (the world) and the
SLAM core (``vo``, ``mapping``, ``labels``) beside each other, never importing one another;
``learn`` and ``cli`` on top.
"""

__version__ = "0.1.0"
