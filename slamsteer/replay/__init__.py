"""A map's fused mesh as a world for the closed loop: renderers of the mesh, the drivable
corridor from the runs, episodes on it (DESIGN.md section 6, ``replay/``)."""
