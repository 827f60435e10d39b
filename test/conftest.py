"""Shared test set-up: a private ROS domain for this test session."""

import os

# A distinct ROS_DOMAIN_ID per test process group, so parallel runs or leftover nodes
# never cross-talk; subprocesses started by the tests inherit it.
if 'FORCECTL_TEST_DOMAIN_SET' not in os.environ:
    os.environ['ROS_DOMAIN_ID'] = str(1 + os.getpid() % 100)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ['FORCECTL_TEST_DOMAIN_SET'] = '1'
os.environ.setdefault('ROS_LOG_DIR', os.path.join('/tmp', f'forcectl_ros_log_{os.getpid()}'))
