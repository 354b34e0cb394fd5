"""One closed loop of kite_towing: recorder, monitor, controller and plant, with the
parameters kite-run gives them for the same options.

    ros2 launch kite_towing kite.launch.py controller:=multistage_1 E0:=3.0 c_tilde:=0.04 \
        monitor:=gate clock:=lockstep out:=runs/ms1_launch

Every kite-run option with a value is a launch argument, named as its Python name
(``c_tilde``, ``wind_mean``, ``x0`` as "theta,phi,psi"); ``ros2 launch kite_towing
kite.launch.py --show-args`` lists them. ``namespace:=boat1`` puts the whole loop under
/boat1 (its topics and its clock), so loops of several boats can share a domain. The
nodes and their parameters come from ``kite_control.tools.loop_nodes`` (the description
kite-run writes to OUT/params).
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from kite_control.tools.launch_file import launch_arguments, launch_nodes

PACKAGE = 'kite_towing'


def _nodes(context, *args, **kwargs):
    values = {name: LaunchConfiguration(name).perform(context)
              for name, _, _ in launch_arguments()}
    return [Node(package=PACKAGE, executable=spec.executable, name=spec.name,
                 namespace=spec.namespace or None,
                 parameters=[spec.parameters], remappings=list(spec.remappings),
                 output='screen')
            for spec in launch_nodes(values)]


def generate_launch_description():
    return LaunchDescription(
        [DeclareLaunchArgument(name, default_value=default, description=text)
         for name, default, text in launch_arguments()]
        + [OpaqueFunction(function=_nodes)])
