"""ament_python package kite_towing: ``ros2 run kite_towing <exe>`` on a full ROS 2 install,
console scripts of the same names in a venv."""

from glob import glob

from setuptools import setup

PACKAGE = 'kite_towing'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=['kite_plant', 'kite_control'],
    data_files=[
        ('share/ament_index/resource_index/packages', [f'resource/{PACKAGE}']),
        (f'share/{PACKAGE}', ['package.xml']),
        (f'share/{PACKAGE}/config', glob('config/*.yaml')),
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
            'plant_node = kite_plant.plant_node:main',
            'nmpc_node = kite_control.nmpc_node:main',
            'recorder_node = kite_control.recorder_node:main',
            'monitor_node = kite_control.monitor_node:main',
            'replay_node = kite_control.replay_node:main',
            # Commands
            'kite-run = kite_control.run:main',
            'kite-periodic = kite_control.periodic_cli:main',
            'kite-study = kite_control.study:main',
            'kite-bench = kite_control.bench:main',
            'kite-chaos = kite_control.chaos:main',
            'kite-replay = kite_control.replay_node:main',
            'kite-analyze = kite_control.analyze_cli:main',
            'kite-bag = kite_control.bag_cli:main',
        ],
    },
)
