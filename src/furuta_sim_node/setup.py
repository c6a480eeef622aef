"""furuta_sim_node: ROS 2 adapters that simulate and excite the pendulum."""
from glob import glob

from setuptools import find_packages, setup

package_name = "furuta_sim_node"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    # the Fast DDS profile the nodes point FASTRTPS_DEFAULT_PROFILES_FILE at (furuta_sim_node.qos)
    package_data={package_name: ["fastdds_stream.xml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
        ("share/" + package_name + "/launch", glob("launch/*.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    # colcon test runs pytest for packages that declare it (setup.cfg [tool:pytest] points it at tests/)
    extras_require={"test": ["pytest"]},
    maintainer="furuta developers",
    maintainer_email="furuta@example.org",
    description="ROS 2 simulator node and experiment driver for the furuta model.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "furuta_sim = furuta_sim_node.cli:furuta_sim",
            "furuta_excite = furuta_sim_node.cli:furuta_excite",
        ],
    },
)
