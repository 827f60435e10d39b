"""
The runtime layer: what runs per sample, in the node and in the offline simulator alike.

The control law, the safety supervisor, the plant simulator, the offline closed loop and the
online stiffness estimate.  Imports the base and analysis layers (to precompute what the
model says about the running loop), never rclpy, matplotlib, the design layer, the nodes or
the tools.
"""
