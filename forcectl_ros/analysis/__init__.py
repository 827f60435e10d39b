"""
The analysis layer: the paper's loop in the frequency and time domain.

The model of the loop, its exact-delay and sampled margins, the disturbance errors, the task
speed, the root locus, step metrics and the identification of a measured loop.  Imports only
the base layer and itself: no rclpy, no matplotlib, nothing of the runtime, design, nodes or
tools.
"""
