from glob import glob

from setuptools import find_packages, setup

package_name = "stiffness_node"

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
    description="Perturbation signal, bag recorder and frequency-domain endpoint impedance of the human arm.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "perturbation = stiffness_node.perturbation_node:main",
            "recorder = stiffness_node.recorder_node:main",
            "stiffness = stiffness_node.analysis_cli:main",
            "stiffness_experiment = stiffness_node.experiment:main",
        ],
    },
)
