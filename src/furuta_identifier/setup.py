"""furuta_identifier: recorder, identifier node and offline identification tools."""
from glob import glob

from setuptools import find_packages, setup

package_name = "furuta_identifier"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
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
    description="ROS 2 recorder, identifier node and offline FOGWO identification for furuta.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "furuta-demo = furuta_identifier.cli_common:furuta_demo",
            "furuta_record = furuta_identifier.cli_common:furuta_record",
            "furuta_identifier = furuta_identifier.cli_common:furuta_identifier_node",
            "furuta-graph = furuta_identifier.cli_common:furuta_graph",
            "furuta-import-csv = furuta_identifier.cli_import:main",
            "furuta-identify = furuta_identifier.cli_identify:main",
            "furuta-study = furuta_identifier.cli_common:furuta_study",
            "furuta-discover = furuta_identifier.cli_discover:main",
        ],
    },
)
