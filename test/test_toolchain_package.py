"""The package is installable: metadata, set-up scripts and the colcon install tree."""

import os
import re
import subprocess
import sys
import xml.etree.ElementTree as ET

import pytest

import ros_helpers

ROOT = ros_helpers.REPO_ROOT
sys.path.insert(0, os.path.join(ROOT, 'tools'))
import fix_wheel_cmake  # noqa: E402

REQUIRED_EXEC_DEPENDS = {'rclpy', 'std_msgs', 'std_srvs', 'diagnostic_msgs', 'elirl_msgs',
                         'python3-numpy', 'python3-scipy', 'python3-rosbags-pip',
                         'python3-yaml'}

#: Keys of rosdistro's rosdep/python.yaml used by the package.xml files (checked against
#: ros/rosdistro: python.yaml, and PR #37795 for python3-rosbags-pip); every other key must
#: be a ROS package name. mcap and threadpoolctl have no rosdep key: they are pip-only
#: (README, "On a real ROS 2 Jazzy install").
ROSDEP_PYTHON_KEYS = {'python3-numpy', 'python3-scipy', 'python3-yaml', 'python3-matplotlib',
                      'python3-pytest', 'python3-rosbags-pip'}
LAUNCH_PACKAGES = {'launch_ros', 'ros2launch', 'launch_testing', 'launch_testing_ros'}
#: What the ros2 CLI kit (../shared/ros2cli/install.sh) installs besides: not on PyPI
CLI_KIT_PACKAGES = LAUNCH_PACKAGES | {'ament_copyright'}
DEPEND_TAGS = ('depend', 'build_depend', 'buildtool_depend', 'exec_depend', 'test_depend',
               'build_export_depend')


def _package_xml(path):
    return ET.parse(os.path.join(ROOT, path)).getroot()


# ------------------------------------------------------------ ROS-free checks

def test_package_xml_declares_format3_ament_python_and_dependencies():
    root = _package_xml('package.xml')
    assert root.get('format') == '3'
    assert root.findtext('name') == 'elirl_ros'
    assert root.findtext('export/build_type') == 'ament_python'
    exec_deps = {e.text for e in root.findall('exec_depend')}
    assert REQUIRED_EXEC_DEPENDS <= exec_deps, REQUIRED_EXEC_DEPENDS - exec_deps
    test_deps = {e.text for e in root.findall('test_depend')}
    assert {'ament_flake8', 'ament_pep257', 'ament_copyright', 'python3-pytest'} <= test_deps


@pytest.mark.parametrize('path', ['package.xml', 'msg_schemas/package.xml'])
def test_every_dependency_is_a_real_rosdep_key(path):
    keys = {e.text for tag in DEPEND_TAGS for e in _package_xml(path).findall(tag)}
    python_keys = {k for k in keys if k.startswith('python')}
    assert python_keys <= ROSDEP_PYTHON_KEYS, python_keys - ROSDEP_PYTHON_KEYS
    ros_names = keys - python_keys - {'elirl_msgs'}
    assert all(re.fullmatch(r'[a-z][a-z0-9_]*', k) for k in ros_names), ros_names
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_prefix
    except ImportError:
        return
    missing = []
    for k in sorted(ros_names):
        try:
            get_package_prefix(k)
        except PackageNotFoundError:
            missing.append(k)
    if ros_helpers.ros2_command() is None:
        # the launch packages and ament_copyright come with the ros2 CLI kit
        # (tools/setup.sh installs it when ../shared/ros2cli exists); a real Jazzy
        # install has them
        missing = [k for k in missing if k not in CLI_KIT_PACKAGES]
    assert not missing, f'not ROS packages of this Jazzy environment: {missing}'


@pytest.mark.parametrize('path', ['package.xml', 'msg_schemas/package.xml'])
def test_maintainer_email_is_accepted_by_catkin_pkg(path):
    # catkin_pkg's own pattern (catkin_pkg/package.py) is used when it is installed
    emails = [m.get('email') for m in _package_xml(path).findall('maintainer')]
    assert emails
    try:
        from catkin_pkg.package import parse_package
    except ImportError:
        pattern = (r'^[-a-zA-Z0-9_%+]+(\.[-a-zA-Z0-9_%+]+)*'
                   r'@[-a-zA-Z0-9%]+(\.[-a-zA-Z0-9%]+)*\.[a-zA-Z]{2,}$')
        assert all(re.match(pattern, e) for e in emails), emails
    else:
        pkg = parse_package(os.path.join(ROOT, path))
        pkg.validate()


def test_setup_cfg_puts_scripts_where_ros2_run_looks():
    import configparser
    cfg = configparser.ConfigParser()
    cfg.read(os.path.join(ROOT, 'setup.cfg'))
    assert cfg['develop']['script_dir'] == '$base/lib/elirl_ros'
    assert cfg['install']['install_scripts'] == '$base/lib/elirl_ros'


def test_setup_py_declares_the_console_scripts():
    text = open(os.path.join(ROOT, 'setup.py')).read()
    for entry in ('learner = elirl_ros.node.learner:main',
                  'record = elirl_ros.node.record:main',
                  'replay = elirl_ros.node.replay:main'):
        assert entry in text


def test_fix_wheel_cmake_rewrites_build_machine_paths_idempotently():
    src = ('INTERFACE_INCLUDE_DIRECTORIES "/opt/python/cp311-cp311/include/python3.11;'
           '/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include"')
    once = fix_wheel_cmake.rewrite(src, '/py/inc', '/np/inc')
    assert once == 'INTERFACE_INCLUDE_DIRECTORIES "/py/inc;/np/inc"'
    assert fix_wheel_cmake.rewrite(once, '/py/inc', '/np/inc') == once
    untouched = 'set(x "/opt/other/include")'
    assert fix_wheel_cmake.rewrite(untouched, '/a', '/b') == untouched


def test_fix_wheel_cmake_rejects_a_prefix_without_share(tmp_path):
    pytest.importorskip('numpy')
    with pytest.raises(SystemExit, match='is not a directory'):
        fix_wheel_cmake.main([str(tmp_path / 'missing')])


def test_fix_wheel_cmake_main_rewrites_files_under_share(tmp_path):
    pytest.importorskip('numpy')
    cm = tmp_path / 'share' / 'x_msgs' / 'cmake'
    cm.mkdir(parents=True)
    f = cm / 'export_x_msgs__rosidl_generator_pyExport.cmake'
    f.write_text('"/opt/python/cp311-cp311/include/python3.11"\n')
    assert fix_wheel_cmake.main([str(tmp_path)]) == 0
    assert '/opt/python' not in f.read_text()


def test_ci_run_is_strict_bash():
    text = open(os.path.join(ROOT, '.ci', 'run')).read()
    assert text.startswith('#!/usr/bin/env bash')
    assert 'set -euo pipefail' in text
    assert 'make test' in text


def _ci_run(tmp_path, pytest_args):
    env = dict(os.environ, PYTEST_ARGS=pytest_args,
               ELIRL_CI_JUNIT=str(tmp_path / 'junit.xml'))
    return subprocess.run(['bash', os.path.join(ROOT, '.ci', 'run')], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600, stdin=subprocess.DEVNULL)


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize('pytest_args, ok, expect', [
    ('-k test_fix_wheel_cmake_rewrites_build_machine_paths_idempotently',
     True, '.ci/run: 1 tests ran'),
    ('-k no_test_is_named_like_this_zzz', False, 'FAILED'),
    ('-k test_package_xml_is_well_formed --deselect test/test_lint.py', False, 'FAILED'),
], ids=['one-test-passes', 'none-collected-fails', 'all-deselected-fails'])
def test_ci_run_exit_code(tmp_path, pytest_args, ok, expect):
    # runs inside the dev env only: outside it, .ci/run would first build .venv
    ros_helpers.require_ros()
    out = _ci_run(tmp_path, pytest_args)
    assert (out.returncode == 0) == ok, out.stdout[-3000:] + out.stderr[-3000:]
    assert expect in out.stdout + out.stderr


def test_test_isolation_environment_is_set():
    # conftest.py sets these for this process and every child it starts
    assert 1 <= int(os.environ['ROS_DOMAIN_ID']) <= 101
    if (os.environ.get('ELIRL_TEST_TRANSPORTS') or 'UDP') == 'UDP':
        # UDPv4 on 127.0.0.1 only (config/fastdds_udp_loopback.xml); SUBNET keeps its transports
        assert os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'SUBNET'
        assert os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'] == ros_helpers.UDP_LOOPBACK_PROFILE
        assert os.path.isfile(ros_helpers.UDP_LOOPBACK_PROFILE)
    else:
        assert os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
        assert 'FASTRTPS_DEFAULT_PROFILES_FILE' not in os.environ


# ------------------------------------------------------------ the colcon install tree

@pytest.mark.ros
def test_install_tree_has_executables_and_ament_index():
    ros_helpers.require_ros()
    for exe in ('learner', 'record', 'replay', 'fitter'):
        assert os.path.isfile(os.path.join(ros_helpers.LIB_DIR, exe)), exe
    from ament_index_python.packages import get_package_prefix, get_package_share_directory
    assert get_package_prefix('elirl_ros') == os.path.join(ros_helpers.INSTALL_DIR, 'elirl_ros')
    share = get_package_share_directory('elirl_ros')
    assert os.path.isfile(os.path.join(share, 'package.xml'))
    msgs_share = get_package_share_directory('elirl_msgs')
    assert os.path.isfile(os.path.join(msgs_share, 'msg', 'Demonstration.msg'))


@pytest.mark.ros
def test_learner_executable_smoke_run():
    ros_helpers.require_ros()
    with ros_helpers.spawn_executable('learner', '--smoke', '--timeout', 20) as proc:
        rc = proc.finish(60)
    assert rc == 0, proc.describe()
    assert proc.events, proc.describe()
    report = proc.events[-1]
    assert report['ok'] is True, report
    assert report['service'].endswith('list_tasks'), report


@pytest.mark.ros
def test_elirl_msgs_imports_in_a_fresh_interpreter():
    ros_helpers.require_ros()
    out = subprocess.run([sys.executable, '-c', 'import elirl_msgs.msg, elirl_msgs.srv; '
                          'print(elirl_msgs.msg.Demonstration.__name__)'],
                         env=ros_helpers.ros_env(), capture_output=True, text=True, timeout=60,
                         cwd='/')
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == 'Demonstration'


def test_env_sh_is_idempotent_and_safe_under_set_eu():
    script = ('set -eu; source tools/env.sh; a="$PATH|$PYTHONPATH|$LD_LIBRARY_PATH|'
              '$AMENT_PREFIX_PATH"; source tools/env.sh; '
              'b="$PATH|$PYTHONPATH|$LD_LIBRARY_PATH|$AMENT_PREFIX_PATH"; '
              '[ "$a" = "$b" ] && echo "$AMENT_PREFIX_PATH"')
    out = subprocess.run(['bash', '-c', script], cwd=ROOT, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    prefixes = out.stdout.strip().split(':')
    assert prefixes[:3] == [os.path.join(ROOT, p) for p in
                            ('install/elirl_ros', 'install/elirl_msgs', '.venv')]


def test_concurrent_runs_get_different_domain_ids():
    # a second run started now (the child) must not get this run's domain
    env = {k: v for k, v in os.environ.items() if k != 'ELIRL_TEST_DOMAIN_ID'}
    env['PYTHONPATH'] = os.path.join(ROOT, 'test')
    out = subprocess.run([sys.executable, '-c', 'import os, conftest; '
                          'print(os.environ["ROS_DOMAIN_ID"])'],
                         env=env, capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    if 'ELIRL_TEST_DOMAIN_ID' not in os.environ:
        assert out.stdout.strip() != os.environ['ROS_DOMAIN_ID']
    assert 1 <= int(out.stdout.strip()) <= 100


def test_setup_never_builds_the_venv_with_its_own_interpreter(tmp_path):
    """
    With tools/env.sh sourced, ``python3`` is .venv's own; setup uses the base one.

    Otherwise a pin change made ``make setup`` delete .venv and then fail to run
    the interpreter it had just deleted ("No such file or directory"), leaving
    no venv at all.
    """
    import shutil
    (tmp_path / 'tools').mkdir()
    shutil.copy(os.path.join(ros_helpers.REPO_ROOT, 'tools', 'setup.sh'), tmp_path / 'tools')
    venv = tmp_path / '.venv'
    subprocess.run([sys.executable, '-m', 'venv', '--without-pip', str(venv)], check=True,
                   timeout=120)
    env = dict(os.environ, PATH=f"{venv / 'bin'}{os.pathsep}{os.environ['PATH']}")
    env.pop('PYTHON', None)
    for extra in ({}, {'PYTHON': str(venv / 'bin' / 'python3')}):
        out = subprocess.run(['bash', str(tmp_path / 'tools' / 'setup.sh'), '--print-python'],
                             env=dict(env, **extra), capture_output=True, text=True,
                             timeout=60, check=True).stdout.strip()
        assert out and not out.startswith(str(venv)), (extra, out)
        version = subprocess.run([out, '-c', 'import sys; print(sys.prefix)'],
                                 capture_output=True, text=True, check=True).stdout.strip()
        assert not version.startswith(str(venv)), version      # not the venv's environment


def test_a_run_without_elirl_msgs_still_collects_every_module():
    """
    Run pytest with launch_testing installed and elirl_msgs not importable.

    The launch test skips, saying why, and the rest is collected. A module-level skip
    in test_launch_learner.py, collected by launch_testing's plugin, ended the whole
    run with "found no collectors" and 0 tests.
    """
    import importlib.util
    if importlib.util.find_spec('launch_testing') is None:
        pytest.skip('launch_testing is not installed (the ros2 CLI kit brings it)')
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join(
        p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p and 'elirl_msgs' not in p)
    proc = subprocess.run(
        [sys.executable, '-m', 'pytest', '-q', '-rs', '-p', 'no:cacheprovider',
         'test/test_launch_learner.py', 'test/test_convert.py'],
        capture_output=True, text=True, cwd=ros_helpers.REPO_ROOT, env=env, timeout=300)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    assert 'found no collectors' not in out, out
    assert re.search(r'SKIPPED \[1\] test/test_launch_learner\.py:\d+: elirl_msgs not built',
                     out), out
    assert re.search(r'\b[1-9]\d* passed', out), out


def test_env_sh_sets_ros_distro_as_a_ros_install_does():
    """``ros2 bag record`` writes ROS_DISTRO into a bag's metadata (empty: a warning)."""
    env = {k: v for k, v in os.environ.items() if k not in ('ROS_DISTRO', 'ROS_VERSION')}
    out = subprocess.run(['bash', '-c', 'source tools/env.sh; echo "$ROS_DISTRO $ROS_VERSION"; '
                          'ROS_DISTRO=rolling; source tools/env.sh; echo "$ROS_DISTRO"'],
                         cwd=ROOT, capture_output=True, text=True, timeout=60, env=env)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split('\n')[:2] == ['jazzy 2', 'rolling']    # a user's value is kept


def test_ros2_bag_tests_skip_with_a_reason_without_the_kit(monkeypatch):
    """Without the rosbag2 kit (no ../shared/rosbag2), test_rosbag2.py skips, saying why."""
    monkeypatch.setattr(ros_helpers, 'ROSBAG2_SETUP', '/nonexistent/local_setup.bash')
    monkeypatch.delenv('ELIRL_TEST_FAST', raising=False)
    with pytest.raises(pytest.skip.Exception, match='not installed'):
        ros_helpers.require_ros2_bag()
