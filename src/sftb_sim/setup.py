"""Build script of the sftb_sim package (ament_python)."""

from setuptools import find_packages, setup

PACKAGE = "sftb_sim"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    package_data={
        "sftb_sim.bridge": ["*.dbc", "*.yaml"],
        "sftb_sim": ["models/*.yaml", "fastdds_profiles.xml"],
    },
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    description="Plant model of the SFTB (pure core), digital-twin node and rig bridge node.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "sftb-twin = sftb_sim.twin_node:main",
            "sftb-bridge = sftb_sim.bridge.node:main",
            "sftb-fake-rig = sftb_sim.fake_rig:main",
        ]
    },
)
