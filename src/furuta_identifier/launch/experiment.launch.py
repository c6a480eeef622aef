"""Simulator + experiment driver + recorder (+ optional predictor), for a full ROS 2 install.

    ros2 launch furuta_identifier experiment.launch.py output:=/tmp/exp1 kind:=multisine amplitude:=0.5 \
        duration:=30.0 mode:=lockstep predictor:=false

The same graph without ``launch`` (not installable in this project's venv): ``furuta-graph run``.
It lives in ``furuta_identifier``, which depends on ``furuta_sim_node``: it starts executables of both.
The simulator reads its parameters from ``config/sim.yaml`` (override with ``sim_params:=FILE``).
Stop with Ctrl-C: the recorder closes the bag on SIGINT.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, RegisterEventHandler
from launch.conditions import IfCondition
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    share = get_package_share_directory("furuta_sim_node")
    arg = LaunchConfiguration
    args = [
        DeclareLaunchArgument("output", description="bag directory to create (must not exist)"),
        DeclareLaunchArgument("storage", default_value="mcap"),
        DeclareLaunchArgument("mode", default_value="lockstep", description="realtime | lockstep"),
        DeclareLaunchArgument("kind", default_value="multisine",
                              description="multisine | chirp | prbs | step | swingup"),
        DeclareLaunchArgument("amplitude", default_value="0.5", description="V"),
        DeclareLaunchArgument("duration", default_value="30.0", description="s"),
        DeclareLaunchArgument("seed", default_value="0"),
        DeclareLaunchArgument("predictor", default_value="false"),
        DeclareLaunchArgument("sim_params", default_value=os.path.join(share, "config", "sim.yaml")),
    ]
    lockstep = PythonExpression(["'", arg("mode"), "' == 'lockstep'"])
    record = Node(package="furuta_identifier", executable="furuta_record", name="furuta_record",
                  parameters=[{"output": arg("output"), "storage": arg("storage"),
                               # lockstep: simulation time as the bag's log time; real time: receive time
                               "log_time": PythonExpression(["'stamp' if ", lockstep, " else 'receive'"])}])
    # every reader of /joint_states is matched before sample 0 (as furuta-graph does): the recorder,
    # the driver when it reads the state (lockstep, swing-up) and the predictor
    js_readers = PythonExpression(["1 + int('", arg("mode"), "' == 'lockstep' or '", arg("kind"),
                                   "' == 'swingup') + int('", arg("predictor"), "' == 'true')"])
    sim = Node(package="furuta_sim_node", executable="furuta_sim", name="furuta_sim",
               parameters=[arg("sim_params"), {"mode": arg("mode"), "wait_for_subscribers": 1,
                                               "wait_for_joint_state_subscribers": js_readers}])
    predictor = Node(package="furuta_identifier", executable="furuta_identifier", name="furuta_identifier",
                     parameters=[{"pairing": PythonExpression(["'order' if ", lockstep, " else 'latest'"]),
                                  "wait_for_subscribers": 1}],
                     condition=IfCondition(arg("predictor")))
    excite = Node(package="furuta_sim_node", executable="furuta_excite", name="furuta_excite",
                  parameters=[{"kind": arg("kind"), "amplitude": arg("amplitude"), "duration": arg("duration"),
                               "seed": arg("seed"), "lockstep": lockstep, "wait_for_recorder": True,
                               "min_subscribers": PythonExpression(["3 if '", arg("predictor"),
                                                                    "' == 'true' else 2"])}])
    # when the driver is done, shut the graph down (the recorder closes the bag on SIGINT)
    done = RegisterEventHandler(OnProcessExit(target_action=excite, on_exit=[EmitEvent(event=Shutdown())]))
    return LaunchDescription(args + [record, sim, predictor, excite, done])
