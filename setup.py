"""ament_python package kite_towing: ``ros2 run kite_towing <exe>`` on a full ROS 2 install,
console scripts of the same names in a venv."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'kite_towing'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(include=['kite_plant', 'kite_plant.*', 'kite_control',
                                    'kite_control.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', [f'resource/{PACKAGE}']),
        (f'share/{PACKAGE}', ['package.xml']),
        (f'share/{PACKAGE}/config', glob('config/*.yaml')),
        (f'share/{PACKAGE}/launch', glob('launch/*.launch.py')),
    ],
    install_requires=['setuptools'],
    extras_require={'bench': ['do-mpc==5.1.2', 'pandas==3.1.2', 'scipy==1.17.1']},
    zip_safe=True,
    maintainer='kite_towing maintainers',
    maintainer_email='dev@kite-towing.local',
    description='Economic and multi-stage NMPC node suite for kite-towed vessels',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            # Nodes (ros2 run kite_towing <exe>)
            'plant_node = kite_plant.ros.plant_node:main',
            'nmpc_node = kite_control.nodes.nmpc_node:main',
            'recorder_node = kite_control.nodes.recorder_node:main',
            'monitor_node = kite_control.nodes.monitor_node:main',
            'replay_node = kite_control.nodes.replay_node:main',
            'estimator_node = kite_control.nodes.estimator_node:main',
            'lifecycle_manager = kite_control.nodes.lifecycle_manager:main',
            # Commands
            'kite-run = kite_control.tools.run:main',
            'kite-periodic = kite_control.tools.periodic_cli:main',
            'kite-study = kite_control.experiments.study_cli:main',
            'kite-bench = kite_control.experiments.bench:main',
            'kite-chaos = kite_control.experiments.chaos:main',
            'kite-replay = kite_control.nodes.replay_node:main',
            'kite-analyze = kite_control.tools.analyze_cli:main',
            'kite-bag = kite_control.tools.bag_cli:main',
        ],
    },
)
