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
            "sftb-codesign = sftb_optimizer.cli.codesign_cli:main",
            "sftb-mcap = sftb_optimizer.cli.mcap_cli:main",
            "sftb-optimizer = sftb_optimizer.ros.node:main",
            "sftb-demo = sftb_optimizer.cli.demo:main",
            "sftb-calibrate = sftb_optimizer.cli.calibrate_cli:main",
            "sftb-disturbance = sftb_optimizer.cli.disturbance_cli:main",
            "sftb-trial = sftb_optimizer.cli.trial_cli:main",
            "sftb-optimize = sftb_optimizer.cli.optimize_cli:main",
            "sftb-up = sftb_optimizer.cli.up:main",
        ]
    },
)
