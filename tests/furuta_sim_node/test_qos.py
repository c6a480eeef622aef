"""The graph's Fast DDS profile (furuta_sim_node.qos.use_stream_profile)."""
from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import xml.etree.ElementTree as ET

from furuta_sim_node import qos

NS = {"p": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}


def test_profile_sets_a_short_writer_heartbeat_as_the_default():
    root = ET.parse(qos.STREAM_PROFILE).getroot()
    writers = root.findall("p:data_writer", NS)
    assert len(writers) == 1 and writers[0].get("is_default_profile") == "true"
    hb = writers[0].find("p:times/p:heartbeatPeriod", NS)
    period = int(hb.find("p:sec", NS).text) + 1e-9 * int(hb.find("p:nanosec", NS).text)
    assert 0.0 < period <= 0.5  # Fast DDS's default, 3 s, is what stalled every process every 3 s
    # only what ROS QoS cannot set: reliability, history and durability still come from the code
    assert writers[0].find("p:qos", NS) is None and writers[0].find("p:topic", NS) is None


def _env_after_use(env: dict[str, str]) -> str:
    code = "from furuta_sim_node import qos; print(qos.use_stream_profile())"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    return out.stdout.strip()


def test_use_stream_profile_points_fast_dds_at_it_unless_the_user_chose_one(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != qos.PROFILE_ENV}
    assert _env_after_use(env) == qos.STREAM_PROFILE
    mine = tmp_path / "mine.xml"
    mine.write_text("<profiles/>")
    assert _env_after_use({**env, qos.PROFILE_ENV: str(mine)}) == str(mine)


def test_the_profile_ships_with_the_package():
    setup = pathlib.Path(__file__).resolve().parents[2] / "src" / "furuta_sim_node" / "setup.py"
    assert "package_data={package_name: [\"fastdds_stream.xml\"]}" in setup.read_text()
    assert os.path.isfile(qos.STREAM_PROFILE)
