"""
forcectl_ros: direct force control for robots in contact with uneven surfaces.

The package is split by layer, and the import rule is the folder rule (a test enforces it):

``base``
    Errors, the one parameter schema, JSON and number formatting.  Imports nothing else.
``analysis``
    The paper's loop: model, exact-delay and sampled margins, disturbance errors, task
    speed, root locus, step metrics, identification.  Imports ``base``.
``runtime``
    What runs per sample, in the node and the offline simulator alike: control law,
    supervisor, plant simulator, offline closed loop, stiffness estimate.  Imports
    ``base`` and ``analysis``.
``design``
    Tuning, the speed-maximising design and the documents several programs serve.
    Imports ``base``, ``analysis`` and ``runtime``.
``nodes``
    The thin ROS 2 shells (rclpy): parse parameters, call the core, publish.
``tools``
    The ``forcectl`` command line, demo, report, figures (matplotlib), benchmarks and the
    fault campaign.  Nothing imports it.

No layer from ``base`` to ``design`` imports rclpy, a ROS message package or matplotlib.
"""

__version__ = '0.1.0'
