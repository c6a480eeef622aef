"""furuta_model: the pure-Python core (no ROS imports)."""
from setuptools import find_packages, setup

package_name = "furuta_model"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools", "numpy", "scipy", "numba", "rosbags", "pyyaml"],
    zip_safe=True,
    # colcon test runs pytest for packages that declare it (setup.cfg [tool:pytest] points it at tests/)
    extras_require={"test": ["pytest"]},
    maintainer="furuta developers",
    maintainer_email="furuta@example.org",
    description="Fractional-order hybrid Furuta pendulum model and FOGWO identification (pure Python).",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "furuta-generate = furuta_model.cli:furuta_generate",
            "furuta-bag = furuta_model.io.bag_repair:main",
        ],
    },
)
