"""
The README's "On a real ROS 2 Jazzy install" path, done literally in a temporary workspace.

The repository is copied (its tracked and untracked-but-not-ignored files: what a
clone of the working tree holds) into ``WS/src/elirl_ros``; then the README's
commands run with the venv's colcon instead of ``/opt/ros/jazzy`` (the venv is the
ROS install here): the ``elirl_msgs`` link, ``colcon build --symlink-install``,
``source install/setup.bash`` and ``ros2 run elirl_ros learner``. The child
environment has none of this checkout's ``install/`` or ``build/`` on any path, so
what runs is the workspace's overlay.
"""

import os
import re
import shutil
import subprocess

import pytest

import ros_helpers

pytestmark = [pytest.mark.ros, pytest.mark.ros2cli, pytest.mark.slow]

ROOT = ros_helpers.REPO_ROOT
README = os.path.join(ROOT, 'README.md')


def _readme_install_block():
    """Return the README's real-install command block (lines), asserting it is there."""
    text = open(README).read()
    m = re.search(r'## On a real ROS 2 Jazzy install\n.*?```bash\n(.*?)```', text, re.S)
    assert m, 'README has no "On a real ROS 2 Jazzy install" bash block'
    return [ln.split('#')[0].strip() for ln in m.group(1).splitlines()
            if ln.split('#')[0].strip()]


def _copy_tree(dst):
    """Copy what a clone of the working tree holds into ``dst``."""
    try:
        out = subprocess.run(['git', 'ls-files', '-co', '--exclude-standard', '-z'], cwd=ROOT,
                             capture_output=True, check=True).stdout
        files = [f for f in out.decode().split('\0') if f]
    except (OSError, subprocess.CalledProcessError):
        files = None
    if files is None:   # not a git checkout: copy minus the ignored build outputs
        shutil.copytree(ROOT, dst, symlinks=True, ignore=shutil.ignore_patterns(
            '.venv', 'build', 'install', 'log', '.git', '__pycache__', 'results'))
        return
    for f in files:
        src = os.path.join(ROOT, f)
        if f == '.venv' or f.startswith(('.venv/', 'build/', 'install/', 'log/')):
            continue
        if not os.path.lexists(src):     # deleted in the working tree
            continue
        target = os.path.join(dst, f)
        os.makedirs(os.path.dirname(target), exist_ok=True)
        shutil.copy2(src, target, follow_symlinks=False)


def _clean_env():
    """Return the dev env (venv = the ROS install) minus this checkout's install/, build/."""
    env = dict(os.environ)
    mine = (os.path.join(ROOT, 'install'), os.path.join(ROOT, 'build'), ROOT,
            ros_helpers.TEST_DIR)
    for var in ('AMENT_PREFIX_PATH', 'CMAKE_PREFIX_PATH', 'PYTHONPATH', 'LD_LIBRARY_PATH',
                'COLCON_PREFIX_PATH', 'PATH'):
        parts = [p for p in env.get(var, '').split(os.pathsep) if p]
        parts = [p for p in parts if not (p in mine or p.startswith(mine[:2]))]
        env[var] = os.pathsep.join(parts)
    env['PYTHONUNBUFFERED'] = '1'
    env.setdefault('OPENBLAS_NUM_THREADS', '1')
    return env


def test_readme_workspace_commands_build_both_packages_and_run(tmp_path):
    ros_helpers.require_ros2()
    if shutil.which('colcon') is None:
        pytest.skip('colcon is not on PATH (run inside the dev env)')
    block = _readme_install_block()
    # the block is what this test does, line for line
    expected = [
        'source /opt/ros/jazzy/setup.bash',
        'mkdir -p ~/ws/src && cd ~/ws/src && git clone <this repository> elirl_ros',
        'ln -s elirl_ros/msg_schemas elirl_msgs',
        'cd ~/ws && rosdep install --from-paths src --ignore-src -y',
        'colcon build --symlink-install',
        'source install/setup.bash',
        'ros2 run elirl_ros learner',
    ]
    assert block == expected, block
    ws = tmp_path / 'ws'
    src = ws / 'src'
    _copy_tree(str(src / 'elirl_ros'))                       # git clone ... elirl_ros
    os.symlink('elirl_ros/msg_schemas', src / 'elirl_msgs')  # ln -s ...
    # (rosdep install: every key is checked in test_toolchain_package.py; no network here)
    env = _clean_env()
    script = (
        'set -e\n'
        f'cd {ws}\n'
        'colcon build --symlink-install --event-handlers console_direct- '
        '>colcon.out 2>&1 || { tail -n 60 colcon.out; exit 1; }\n'
        'source install/setup.bash\n'
        'echo "PREFIX $(ros2 pkg prefix elirl_ros)"\n'
        'echo "MSGS $(ros2 pkg prefix elirl_msgs)"\n'
        'ros2 pkg executables elirl_ros\n'
        'exec ros2 run elirl_ros learner --smoke --timeout 60\n')
    proc = subprocess.run(['bash', '-c', script], env=env, capture_output=True, text=True,
                          timeout=1200)
    out = proc.stdout
    assert proc.returncode == 0, out + proc.stderr
    assert f'PREFIX {ws}/install/elirl_ros' in out, out
    assert f'MSGS {ws}/install/elirl_msgs' in out, out
    assert 'elirl_ros learner' in out, out
    assert '"ok": true' in out and '"service": "/list_tasks"' in out, out
    built = open(ws / 'colcon.out').read()
    assert re.search(r'Summary: 2 packages finished', built), built
