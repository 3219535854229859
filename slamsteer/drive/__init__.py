"""Closed-loop driving: episodes from a town's road graph, the control loop (render -> controller
-> bicycle), the lane metrics. The only layer that imports both the simulator and the learned
controller (DESIGN.md section 6)."""
