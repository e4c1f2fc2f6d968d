"""Build script of redpar_ros (ament_python; also installable with plain pip)."""
from glob import glob
import os

from setuptools import Extension, find_packages, setup

package_name = 'redpar_ros'
share = os.path.join('share', package_name)


def _data_files():
    """
    Return the data files: the ament index marker, package.xml and the data folders.

    Folders are globbed, so a folder that does not exist (yet) is skipped
    instead of breaking the build.
    """
    files = [
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        (share, ['package.xml']),
    ]
    for folder, pattern in (('config', '*.yaml'),
                            ('msg_examples', '*.yaml'),
                            ('launch', '*.py')):
        found = sorted(glob(os.path.join(folder, pattern)))
        if found:
            files.append((os.path.join(share, folder), found))
    return files


setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    # The model's scalar hot path in C (redpar_ros/_dynamics.c): optional, so a
    # machine without a C compiler builds the package without it and the model
    # runs its Python path (the same floats). -ffp-contract=off: no fused
    # multiply-add, so the C path rounds as the Python one does.
    ext_modules=[Extension('redpar_ros._dynamics', ['redpar_ros/_dynamics.c'],
                           extra_compile_args=['-ffp-contract=off'], optional=True),
                 # GPC's small dense linear algebra (redpar_ros/_gpc.c): optional too;
                 # without it GPC runs its numpy path (the same to round-off).
                 Extension('redpar_ros._gpc', ['redpar_ros/_gpc.c'], optional=True)],
    data_files=_data_files(),
    install_requires=['setuptools'],
    zip_safe=False,
    maintainer='redpar_ros maintainers',
    maintainer_email='redpar@example.org',
    description='Control of a redundantly actuated planar parallel robot (ROS 2 Jazzy).',
    license='Apache-2.0',
    extras_require={'test': ['pytest']},
    entry_points={
        'console_scripts': [
            'trajectory_publisher = redpar_ros.nodes.trajectory_publisher:main',
            'controller = redpar_ros.nodes.controller:main',
            'plant_simulator = redpar_ros.nodes.plant_simulator:main',
            'recorder = redpar_ros.nodes.recorder:main',
            'redpar-bringup = redpar_ros.nodes.bringup:main',
            'redpar-sim = redpar_ros.sim:main',
            'redpar-replay = redpar_ros.replay:main',
            'redpar-analyze = redpar_ros.analysis:main',
            'redpar-bench = redpar_ros.bench:main',
        ],
    },
)
