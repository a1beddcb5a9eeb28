from setuptools import find_packages, setup

package_name = "mstrack_msgs_py"

setup(
    name=package_name,
    version="0.1.0",
    description="mstrack wire contract: topics, QoS, frames and message conversions",
    license="Apache-2.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    python_requires=">=3.11",
)
