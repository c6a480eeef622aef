"""Shared fixtures. ROS tests get their own domain id per session to stay off other graphs."""
from __future__ import annotations

import os
import pathlib

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("MPLBACKEND", "Agg")
_logdir = pathlib.Path(__file__).resolve().parent.parent / ".ros_log"
_logdir.mkdir(exist_ok=True)
os.environ.setdefault("ROS_LOG_DIR", str(_logdir))
os.environ.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))

REPO = pathlib.Path(__file__).resolve().parent.parent
SHARED = REPO.parent / "shared"
QUBE_DATA = SHARED / "data" / "qube-servo2"
