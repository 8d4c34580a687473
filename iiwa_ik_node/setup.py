from glob import glob

from setuptools import find_packages, setup

package_name = "iiwa_ik_node"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="iiwa stiffness maintainers",
    maintainer_email="maintainers@iiwa-stiffness.invalid",
    description="Inverse kinematics of the KUKA LBR iiwa 14 R820 (NR, LM, BFGS) and the real-time IK node.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "iiwa_ik = iiwa_ik_node.ik_node:main",
        ],
    },
)
