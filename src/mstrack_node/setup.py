from setuptools import find_packages, setup

package_name = "mstrack_node"

setup(
    name=package_name,
    version="0.1.0",
    description="mstrack mobile sensor node: algorithm core and rclpy node",
    license="Apache-2.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    python_requires=">=3.11",
    entry_points={
        "console_scripts": [
            "sensor_node = mstrack_node.sensor_node:main",
        ],
    },
)
