from glob import glob

from setuptools import find_packages, setup

package_name = "mace_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(include=["mace_ros", "mace_ros.*"]),
    package_data={"mace_ros": ["models/*.pt", "models/*.md"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
        ("lib/" + package_name, ["scripts/ik_server"]),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="mace_ros developers",
    maintainer_email="dev@mace-ros.invalid",
    description="Collision-free IK served by an autoregressive prior fine-tuned with MACE.",
    license="Apache-2.0",
    # colcon picks its test runner from here (`tests_require` is gone from current setuptools).
    extras_require={"test": ["pytest", "pytest-timeout"]},
    entry_points={
        "console_scripts": [
            "ik_server = mace_ros.ros.node:main",
            "mace-ros = mace_ros.cli:main",
        ],
    },
)
