"""Build script of forcectl_ros (ament_python; also pip-installable)."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'forcectl_ros'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml') + glob('config/*.xml')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='forcectl_ros developers',
    maintainer_email='forcectl@example.com',
    description='Direct force control (PID, force in, velocity out) for robots in contact '
                'with uneven surfaces: analysis, design, simulation and ROS 2 nodes.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'forcectl = forcectl_ros.tools.cli:main',
            'force_controller = forcectl_ros.nodes.force_controller:main',
            'sim_plant = forcectl_ros.nodes.sim_plant:main',
            'design_service = forcectl_ros.nodes.design_service:main',
        ],
    },
)
