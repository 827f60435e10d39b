"""
forcectl_ros: direct force control for robots in contact with uneven surfaces.

The core modules (analysis, design, simulation, control law) import neither
rclpy nor matplotlib; ``forcectl_ros.nodes`` holds the thin ROS 2 shell and
``forcectl_ros.tools.plots`` the figures.
"""

__version__ = '0.1.0'
