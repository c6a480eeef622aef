"""Topic names and QoS profiles shared by the simulator, the driver and their tests (the graph's contract)."""
from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

VOLTAGE = "/furuta/voltage"
APPLIED_VOLTAGE = "/furuta/applied_voltage"
JOINT_STATES = "/joint_states"
CLOCK = "/clock"
JOINT_NAMES = ("arm_joint", "pendulum_joint")

#: Reliable, volatile, a deep queue: at 500 Hz a subscriber that stalls for 2 s still loses nothing.
STREAM = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.VOLATILE)
#: /clock: reliable publisher (compatible with rclpy's best-effort time-source subscription).
CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
