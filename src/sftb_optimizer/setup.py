"""Build script of the sftb_optimizer package (ament_python); its metadata is in setup.cfg."""

from setuptools import setup

setup()
