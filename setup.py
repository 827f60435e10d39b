"""Build script of forcectl_ros (ament_python; also pip-installable)."""

import os
from glob import glob

from setuptools import find_packages, setup
from setuptools.command.install_scripts import install_scripts

package_name = 'forcectl_ros'
ON_PATH = ('forcectl',)
"""Console scripts that are command-line tools, also put on PATH in a colcon workspace."""


class InstallScripts(install_scripts):
    """
    Install the console scripts; in an ament layout, link the tools into ``<prefix>/bin``.

    ament_python installs every console script into ``lib/<package>`` (``setup.cfg``), where
    ``ros2 run`` finds the nodes but a shell does not.  ``forcectl`` is a command-line tool,
    so ``bin/forcectl`` -> ``../lib/forcectl_ros/forcectl`` is added (and recorded, so a
    rebuild or an uninstall removes it); colcon's ``setup.bash`` puts ``<prefix>/bin`` on
    ``PATH``.  A pip install (scripts already in ``bin``) is left as it is.
    """

    def run(self):
        """Install the scripts, then add the links."""
        super().run()
        target = os.path.normpath(os.path.abspath(self.install_dir))
        lib = os.path.dirname(target)
        if os.path.basename(target) != package_name or os.path.basename(lib) != 'lib':
            return
        bin_dir = os.path.join(os.path.dirname(lib), 'bin')
        os.makedirs(bin_dir, exist_ok=True)
        for name in ON_PATH:
            script = os.path.join(target, name)
            link = os.path.join(bin_dir, name)
            if not os.path.isfile(script):
                continue
            if os.path.lexists(link):
                os.remove(link)
            os.symlink(os.path.relpath(script, bin_dir), link)
            self.outfiles.append(link)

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
    cmdclass={'install_scripts': InstallScripts},
    entry_points={
        'console_scripts': [
            'forcectl = forcectl_ros.tools.cli:main',
            'force_controller = forcectl_ros.nodes.force_controller:main',
            'sim_plant = forcectl_ros.nodes.sim_plant:main',
            'design_service = forcectl_ros.nodes.design_service:main',
        ],
    },
)
