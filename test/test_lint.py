"""Linters run as tests (as ament_flake8 would) over the package's build/set-up files.

Scope is the skeleton's files (set-up tools, test helpers, setup.py); other
modules can add themselves to ``FILES`` once they are flake8-clean.
"""

import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FILES = ['setup.py', 'tools', 'test/conftest.py', 'test/ros_helpers.py', 'test/test_lint.py',
         'test/test_toolchain_dds.py', 'test/test_toolchain_package.py',
         'test/test_toolchain_serialization.py']


def test_flake8_clean():
    pytest.importorskip('flake8', reason='flake8 not installed (it is in the dev env)')
    out = subprocess.run([sys.executable, '-m', 'flake8', '--max-line-length', '99', *FILES],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr


@pytest.mark.parametrize('path', ['package.xml', 'msg_schemas/package.xml'])
def test_package_xml_is_well_formed(path):
    import xml.etree.ElementTree as ET
    ET.parse(os.path.join(ROOT, path))
