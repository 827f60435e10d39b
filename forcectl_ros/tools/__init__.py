"""
The tools: the ``forcectl`` command line and the programs it runs.

The CLI, the demo, the HTML report and its figures, the benchmarks and the fault campaign.
The top layer: it may import every other one (and rclpy and matplotlib); nothing imports it.
"""
