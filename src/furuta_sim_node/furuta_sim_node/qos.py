"""Topic names and QoS profiles shared by the simulator, the driver and their tests (the graph's contract)."""
from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

VOLTAGE = "/furuta/voltage"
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
    """The executor the nodes spin in: ``SingleThreadedExecutor``.

    Not the MultiThreadedExecutor, which drops messages at 500 Hz here; ``rclpy.experimental.
    EventsExecutor`` was tried for lockstep and received nothing in the simulator (measured), so it is
    not used.
    """
    from rclpy.executors import SingleThreadedExecutor

    return SingleThreadedExecutor(context=context)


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


def init_without_signal_handlers(args=None) -> None:
    """``rclpy.init`` leaving SIGINT/SIGTERM to :class:`StopFlag`."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
