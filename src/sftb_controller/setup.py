"""Build script of the sftb_controller package (ament_python); its metadata is in setup.cfg."""

from setuptools import setup

setup()
