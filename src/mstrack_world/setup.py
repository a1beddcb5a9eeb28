from setuptools import find_packages, setup

package_name = "mstrack_world"

setup(
    name=package_name,
    version="0.1.0",
    description="mstrack simulated world, reference simulator, metrics and CLI",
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
            "world_node = mstrack_world.world_node:main",
            "mstrack = mstrack_world.cli:main",
        ],
    },
)
