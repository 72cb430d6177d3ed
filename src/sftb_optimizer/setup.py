"""Build script of the sftb_optimizer package (ament_python)."""

from setuptools import find_packages, setup

PACKAGE = "sftb_optimizer"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    description="Simulation, sensitivities, margins, co-design; recorder, optimizer node, CLI.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "sftb-codesign = sftb_optimizer.cli:main",
            "sftb-mcap = sftb_optimizer.mcap_cli:main",
            "sftb-optimizer = sftb_optimizer.node:main",
            "sftb-demo = sftb_optimizer.demo:main",
            "sftb-calibrate = sftb_optimizer.calibrate:main",
            "sftb-disturbance = sftb_optimizer.disturbance_cli:main",
            "sftb-trial = sftb_optimizer.trial_cli:main",
            "sftb-optimize = sftb_optimizer.optimize_cli:main",
            "sftb-up = sftb_optimizer.up:main",
        ]
    },
)
