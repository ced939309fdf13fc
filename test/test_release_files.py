"""
Release files agree: LICENSE, CHANGELOG.rst and the version of both packages.

Both ``package.xml`` files declare ``BSD-3-Clause``: each package ships that licence's
text, and a ``CHANGELOG.rst`` in the ROS format (read with ``catkin_pkg``, as
``catkin_generate_changelog`` and bloom read it) whose newest entry is the version that
``package.xml`` and ``setup.py`` give.
"""

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = {'elirl_ros': REPO, 'elirl_msgs': REPO / 'msg_schemas'}


def _manifest(path):
    from catkin_pkg.package import parse_package
    return parse_package(str(path / 'package.xml'))


@pytest.mark.parametrize('name', sorted(PACKAGES))
def test_package_ships_its_licence_text(name):
    pkg = _manifest(PACKAGES[name])
    assert pkg.name == name and [str(x) for x in pkg.licenses] == ['BSD-3-Clause']
    text = (PACKAGES[name] / 'LICENSE').read_text()
    assert text.startswith('BSD 3-Clause License')
    assert 'Neither the name of the copyright holder nor the names of its' in text


@pytest.mark.parametrize('name', sorted(PACKAGES))
def test_changelog_is_rosdoc_format_and_names_the_version(name):
    from catkin_pkg.changelog import get_changelog_from_path
    path = PACKAGES[name] / 'CHANGELOG.rst'
    changelog = get_changelog_from_path(str(path), name)
    versions = [v for v, _, _ in changelog.foreach_version()]
    assert versions and versions[0] == _manifest(PACKAGES[name]).version
    assert f'Changelog for package {name}' in path.read_text()


def test_versions_agree():
    setup = (REPO / 'setup.py').read_text()
    setup_version = re.search(r"version='([^']+)'", setup).group(1)
    assert {_manifest(p).version for p in PACKAGES.values()} == {setup_version}
