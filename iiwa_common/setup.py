from setuptools import find_packages, setup

package_name = "iiwa_common"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="iiwa stiffness maintainers",
    maintainer_email="maintainers@iiwa-stiffness.invalid",
    description="Shared layer of the iiwa packages: kinematics, CDR, ROS plumbing, real-time "
    "scheduling, parameters, the cyclic-node base.",
    license="Apache-2.0",
)
