"""Topic names and QoS profiles shared by the simulator, the driver and their tests (the graph's contract)."""
from __future__ import annotations

import os

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

VOLTAGE = "/furuta/voltage"
#: lockstep, open loop: std_msgs/Float64MultiArray, a block of voltages (V), one simulator step each, in order
VOLTAGE_BLOCK = "/furuta/voltage_block"
APPLIED_VOLTAGE = "/furuta/applied_voltage"
JOINT_STATES = "/joint_states"
CLOCK = "/clock"
JOINT_NAMES = ("arm_joint", "pendulum_joint")

#: Reliable, volatile, keep-all: a slow reader (a recorder writing a bag) applies back-pressure to the
#: writer instead of losing samples that a keep-last history would overwrite before they were acked.
STREAM = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.VOLATILE)
#: /clock: reliable publisher (compatible with rclpy's best-effort time-source subscription).
CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)



def make_executor(context=None):
    """The executor the nodes spin in: ``rclpy.experimental.EventsExecutor`` where rclpy has it
    (Jazzy since rclpy 7.1.4), else ``SingleThreadedExecutor``.

    Measured here (``scripts/bench_graph.py --profile``): a raw subscription callback costs about
    4x less CPU under the EventsExecutor, and the recorder (two messages a sample) is what bounds a
    lockstep run. Never the MultiThreadedExecutor, which drops messages at 500 Hz here.
    """
    try:
        from rclpy.experimental import EventsExecutor
    except ImportError:
        from rclpy.executors import SingleThreadedExecutor

        return SingleThreadedExecutor(context=context)
    return EventsExecutor(context=context)


def publish_reliably(pub, msg, timeout: float = 30.0) -> float:
    """``pub.publish(msg)``, retried while the writer's keep-all history is full; returns the seconds
    it waited (0.0 when the first write went through).

    Keep-all is bounded in practice (Fast DDS: 5000 unacknowledged samples a writer, then the write
    blocks 0.1 s and fails with ``RCLError``, a ``RuntimeError``; nothing is written then). A
    simulator stepping a block of voltages outruns the recorder, so a failed write is back-pressure,
    not loss: wait and write the same message again. Raises the error after ``timeout`` s.
    """
    import time

    try:
        pub.publish(msg)
        return 0.0
    except RuntimeError:
        t0 = time.monotonic()
    while True:
        time.sleep(0.001)
        try:
            pub.publish(msg)
            return time.monotonic() - t0
        except RuntimeError:
            if time.monotonic() - t0 > timeout:
                raise


class StopFlag:
    """SIGINT/SIGTERM set a flag instead of interrupting a callback half-way.

    Use with ``rclpy.init(signal_handler_options=SignalHandlerOptions.NO)``: a step that has published
    its applied voltage then always publishes its JointState too, so a bag never ends on half a pair.
    """

    def __init__(self) -> None:
        import signal

        self.signum: int | None = None
        self.count = 0  # signals received (a second one can end a linger)
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, self._handler)

    def _handler(self, signum: int, frame: object) -> None:
        self.signum = signum
        self.count += 1

    def __bool__(self) -> bool:
        return self.signum is not None


#: Fast DDS profile of the graph's processes (writers' heartbeat every 0.1 s instead of 3 s; the file says why).
STREAM_PROFILE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "fastdds_stream.xml")
PROFILE_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"


def use_stream_profile() -> str:
    """Point Fast DDS at :data:`STREAM_PROFILE` unless the user's environment names a profile file already;
    call before ``rclpy.init``. Returns the profile file in use.

    The stream topics are reliable keep-all, acknowledged on each writer's heartbeat, which Fast DDS
    sends every 3 s by default: every 3 s each process released 1,500 samples a topic at once and
    stalled 20-45 ms (the predictor's latency tail on a real run, five topics in). Other RMWs ignore
    the variable.
    """
    return os.environ.setdefault(PROFILE_ENV, STREAM_PROFILE)


def init_without_signal_handlers(args=None) -> None:
    """``rclpy.init`` leaving SIGINT/SIGTERM to :class:`StopFlag` (with :func:`use_stream_profile`)."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    use_stream_profile()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
