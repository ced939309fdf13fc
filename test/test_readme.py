"""
The command blocks of README.md and docs/*.md, executed (so they cannot go stale).

Every fenced ``bash`` / ``python`` block a user runs is listed in :data:`REGISTRY`
under (file, section heading, first line), with the test that runs it (here or in
another module) or, for the blocks no test can run, the reason;
:func:`test_every_command_block_is_registered` walks README.md and every page under
docs/ and fails on a block that is not listed, so a new block needs a test. The
tests here run blocks the way a user would and compare the quoted output
(``quoted_output_matches``: exact text and numbers, ``...`` lines and ``...`` inside
a line skipped, timings free).
"""

import glob
import os
import re
import shlex
import subprocess
import sys

import pytest

import ros_helpers

ROOT = ros_helpers.REPO_ROOT
README = os.path.join(ROOT, 'README.md')
ALGORITHM, BAGS, LEARNER = 'docs/algorithm.md', 'docs/bags.md', 'docs/learner.md'
CROSSDOMAIN = 'docs/crossdomain.md'
TIMEOUT = 90.0

#: (file, heading, start of the block's first line) -> the test that runs it, or
#: 'exempt: why'.
REGISTRY = {
    ('README.md', '## Quick start', 'make demo     # set up (first time: several minutes)'):
        'test_readme.py::test_make_demo_output (make demo); make test: exempt: it runs this '
        'suite, which cannot run itself (.ci/run, its CI form, is tested in '
        'test_toolchain_package.py::test_ci_run_exit_code)',
    ('README.md', '## On a real ROS 2 Jazzy install', 'source /opt/ros/jazzy/setup.bash'):
        'test_workspace_install.py::test_readme_workspace_commands_build_both_packages_and_run',
    ('README.md', '## Tutorial: five minutes with the learner', 'ros2 run elirl_ros learner'):
        'test_readme.py::test_tutorial',
    ('README.md', '## Tutorial: five minutes with the learner',
     'ros2 run elirl_ros replay $(ros2 pkg prefix elirl_ros)'): 'test_readme.py::test_tutorial',
    ('README.md', '## Tutorial: five minutes with the learner',
     'ros2 service call /list_tasks elirl_msgs/srv/ListTasks'): 'test_readme.py::test_tutorial',
    ('README.md', '## Tutorial: five minutes with the learner', 'rviz2 -d '):
        'test_readme.py::test_tutorial (the configuration file it names is installed; '
        'rviz2 itself is not in the environment: test_viz_configs.py checks the file)',
    ('README.md', '## Tutorial: five minutes with the learner',
     'ros2 topic echo --once --qos-durability transient_local --qos-reliability reliable \\'):
        'test_readme.py::test_tutorial',
    ('docs/setup.md', '## Using the environment in your shell', 'source tools/env.sh'):
        'test_readme.py::test_env_block_smoke',
    ('docs/setup.md', '## Keeping your nodes apart: `ROS_DOMAIN_ID`',
     'export ROS_DOMAIN_ID=77'): 'test_readme.py::test_domain_id_block',
    ('docs/setup.md', '## On a real ROS 2 Jazzy install', 'source /opt/ros/jazzy/setup.bash'):
        "test_readme.py::test_setup_page_install_block_is_the_readmes (the README's block, "
        'which test_workspace_install.py runs)',
    ('docs/learner.md', '## Starting the learner', 'source tools/env.sh'):
        'test_ros2cli.py::learner (ros2 run ... --params-file), '
        'test_ros2cli.py::test_ros2_launch_learner_with_arguments, '
        'test_ros2cli.py::test_ros2_launch_multi_robot',
    ('docs/learner.md', '## Rewards a late subscriber can trust',
     'ros2 topic echo --once --qos-durability transient_local --qos-reliability reliable \\'):
        'test_ros2cli.py::test_topic_echo_once_returns_the_current_reward',
    ('docs/learner.md', '## Rewards a late subscriber can trust', 'import rclpy'):
        'test_readme.py::test_python_publish_example_and_late_subscriber_example',
    ('docs/learner.md', '## Sending tasks and demonstrations from Python', 'import rclpy'):
        'test_readme.py::test_python_publish_example_and_late_subscriber_example',
    ('docs/learner.md', '## Services', 'import rclpy'):
        'test_readme.py::test_services_python_block_output',
    ('docs/learner.md', '## Services', 'ros2 service call /list_tasks elirl_msgs/srv/ListTasks'):
        'test_ros2cli.py::test_service_call_every_service, '
        'test_ros2cli.py::test_param_list_get_describe, '
        'test_ros2cli.py::test_param_set_refusals_and_accepted_change',
    ('docs/learner.md', '## Actions',
     'ros2 action list -t          # /reoptimize [elirl_msgs/action/Reoptimize] '
     '(asks the daemon: poll)'):
        'test_node_actions.py::test_ros2_action_list_info_and_send_goal_with_feedback, '
        'test_node_actions.py::test_ctrl_c_to_ros2_action_send_goal_cancels_and_changes_nothing',
    ('docs/lifecycle.md', '# A managed (lifecycle) learner',
     'ros2 run elirl_ros managed_learner --ros-args -p knowledge_base:=/tmp/kb'):
        'test_managed_learner.py::test_lifecycle_from_unconfigured_to_shutdown (ros2 run, '
        'every ros2 lifecycle verb); managed:=true: test_managed_learner.py::test_ros2_launch_'
        'managed_learner',
    ('docs/bags.md', '# Bags',
     "# record the learner's four topics (relative names: tasks, demonstrations,"):
        'test_readme.py::test_record_and_replay_output',
    ('docs/bags.md', '# Bags', 'python -m elirl_ros.bag info bags/objectworld_sample.mcap      '
                               '# topics, types, counts, QoS'):
        'test_readme.py::test_bag_info_and_learn_output (info, learn); generate, synth: '
        'test_record_replay.py::test_generate_cli',
    ('docs/fleet.md', '# A fleet: fitters, parallel fits, many tasks',
     'install/elirl_ros/lib/elirl_ros/learner --ros-args -r __ns:=/fleet \\'):
        'test_node_fitter.py::test_fitter_to_learner_equals_offline_and_bad_fits_are_rejected '
        '(a learner under /fleet and a fitter under /robot1 remapped into it); with '
        'state_dir: test_node_fitter.py::test_fitter_killed_and_restarted_on_its_state_dir_'
        'resumes',
    ('docs/persistence.md', '# Persistence and restart',
     'export FASTRTPS_DEFAULT_PROFILES_FILE=$(ros2 pkg prefix elirl_ros)/share/elirl_ros/'
     'config/fastdds_udp_loopback.xml'):
        'test_readme.py::test_udp_loopback_profile_block; the profile itself: '
        'test_shm_cleanup.py::test_the_runs_children_talk_udp_on_loopback_only',
    ('docs/bags.md', '## With the real `ros2 bag`',
     'source tools/env.sh && source .venv/opt/rosbag2/'):
        'test_rosbag2.py::test_ros2_bag_info_readme_block (info), '
        'test_rosbag2.py::test_ros2_bag_record_then_bag_learn_equals_learning_the_sample '
        '(record, learn), test_rosbag2.py::test_a_bag_recorded_by_ros2_bag_replays_with_the_'
        'package (replay)',
    ('docs/bags.md', '## With the real `ros2 bag`', 'ros2 run elirl_ros learner &'):
        'test_rosbag2.py::test_ros2_bag_play_into_a_learner_equals_the_packages_replay',
    ('docs/continuous.md', '# Continuous tasks (AME-IRL)',
     'ros2 launch elirl_ros learner.launch.py namespace:=cont \\'):
        'test_readme.py::test_continuous_tasks_block (learn, with plain Python; the '
        'learner under /cont with config/learner_continuous.yaml, started as the launch '
        'file does); launch arguments: test_ros2cli.py::test_ros2_launch_learner_with_'
        'arguments',
    ('docs/crossdomain.md', '# Cross-domain groups', 'source tools/env.sh'):
        'test_readme.py::test_crossdomain_walkthrough (the real ros2 run, replay and '
        'service call)',
    ('docs/crossdomain.md', '## Feature names: the correspondence prior', 'import dataclasses'):
        'test_docs_crossdomain_names.py::test_the_correspondence_block_prints_what_it_says',
    ('docs/algorithm.md', '## The algorithm core as a library', 'import numpy as np'):
        'test_readme.py::test_core_library_block_output',
    ('docs/experiments.md', '# Experiments and results', 'python -m elirl_ros.experiments '):
        'test_experiments.py (python -m elirl_ros.experiments objectworld --quick); the '
        'experiment names: test_readme.py::test_experiments_usage_line_names_every_experiment',
    ('docs/testing.md', '# Tests', 'make test                                          '
                                   '# everything, inside the env'):
        'exempt: it runs this suite (make test PYTEST_ARGS=... selections are how these '
        'tests are run); .ci/run: test_toolchain_package.py::test_ci_run_exit_code',
}


def documents():
    """Return the documents whose blocks are registered: README.md and docs/**/*.md."""
    pages = sorted(os.path.relpath(p, ROOT) for p in glob.glob(
        os.path.join(ROOT, 'docs', '**', '*.md'), recursive=True))
    return ['README.md'] + [p for p in pages if not p.startswith(os.path.join('docs', '_'))]


def fenced_blocks(text=None, doc='README.md'):
    """Return ``(heading, tag, body, end)`` of every fenced block of ``doc``, in order."""
    if text is None:
        with open(os.path.join(ROOT, doc), encoding='utf-8') as f:
            text = f.read()
    out, heading, pos = [], '', 0
    fence = re.compile(r'^```(\w*)\n(.*?)^```', re.M | re.S)
    head = re.compile(r'^(#{1,6} .*)$', re.M)
    while True:
        m = fence.search(text, pos)
        heads = [h.group(1) for h in head.finditer(text, pos, m.start() if m else len(text))]
        if heads:
            heading = heads[-1]
        if not m:
            return out
        out.append((heading, m.group(1), m.group(2), m.end()))
        pos = m.end()


def blocks(heading, lang=None, doc='README.md'):
    """Return the bodies of the fenced blocks under a heading of ``doc``, optionally of one tag."""
    return [b for h, tag, b, _ in fenced_blocks(doc=doc) if h == heading
            and (lang is None or tag == lang)]


def output_after(heading, first, doc='README.md'):
    """Return the untagged block that follows the command block (heading, first line)."""
    bl = fenced_blocks(doc=doc)
    for i, (h, tag, body, _) in enumerate(bl):
        if h == heading and body.splitlines()[0] == first:
            for h2, tag2, body2, _ in bl[i + 1:]:
                if tag2 == '':
                    return body2
    raise AssertionError(f'no output block after {doc} {heading!r} / {first!r}')


_NUM = re.compile(r'(?<![\w.])[-+]?\d+(?:\.\d*)?(?:e[-+]?\d+)?')
_ANY_NUM = r'([-+]?\d+(?:\.\d*)?(?:e[-+]?\d+)?)'
#: A printed negative zero (``-0``, ``-0.``, ``-0.000``): never printed by our code.
NEGATIVE_ZERO = re.compile(r'(?<![\w.])-0(?:\.0*)?(?![\d.e])')

#: README quotes were made on the development machine (test/committed.py's rule):
#: a quoted decimal matches within TEXT_RTOL of itself + TEXT_ATOL of the line's
#: largest quoted decimal + one unit in the line's last printed digit; integers
#: (counts, versions, sizes) exactly. Another BLAS kernel moved quoted numbers by
#: at most 2e-3 relative (the issue's table, test_quoted_numbers_tolerance).
TEXT_RTOL = 1e-2
TEXT_ATOL = 1e-3


def _is_integer(token):
    return re.fullmatch(r'[-+]?\d+', token) is not None


def _decimals(token):
    m = re.fullmatch(r'[-+]?\d+(?:\.(\d*))?(?:e([-+]?\d+))?', token)
    return len(m.group(1) or '') - int(m.group(2) or 0)


def _line_regex(quoted, free):
    """Return a regex for one quoted line and the quoted tokens of its compared numbers."""
    parts, pos, k, compared = [], 0, 0, []
    for m in _NUM.finditer(quoted):
        parts.append(re.escape(quoted[pos:m.start()]))
        if free(quoted, k):
            parts.append(r'[-+]?[\d.]+(?:e[-+]?\d+)?')
        else:
            parts.append(_ANY_NUM)
            compared.append(m.group())
        pos, k = m.end(), k + 1
    parts.append(re.escape(quoted[pos:]))
    rx = ''.join(parts).replace(re.escape('...'), '.*')
    return re.compile(r'\s+'.join(p for p in re.split(r'(?:\\ )+', rx)) + r'\s*$'), compared


def numbers_match(quoted_tokens, actual_tokens):
    """Whether printed numbers match the quoted ones (exact integers, decimals within TEXT_*)."""
    decimals = [t for t in quoted_tokens if not _is_integer(t)]
    scale = max((abs(float(t)) for t in decimals), default=0.0)
    unit = 10.0 ** -max((_decimals(t) for t in decimals), default=0)
    for q, a in zip(quoted_tokens, actual_tokens):
        if _is_integer(q):
            if not _is_integer(a) or int(q) != int(a):
                return False
        elif abs(float(a) - float(q)) > TEXT_RTOL * abs(float(q)) + TEXT_ATOL * scale + unit:
            return False
    return True


def timing(quoted, k):
    """Numbers followed by a unit of time are timings: free."""
    nums = list(_NUM.finditer(quoted))
    tail = quoted[nums[k].end():]
    return bool(re.match(r'\s*(s|ms)\b', tail))


def quoted_output_matches(quoted, actual, free=timing):
    """
    Assert that the quoted output's lines occur in ``actual``, in order.

    A line ``...`` skips any number of lines; ``...`` inside a line matches
    anything; a number ``free(line, k)`` says is timing-dependent matches any
    number; every other number matches by :func:`numbers_match` (integers exactly,
    decimals within the comparison rule's tolerance); every other character must be
    equal (runs of spaces match runs of spaces). A matched line must not print a
    negative zero.
    """
    lines = [ln for ln in actual.splitlines()]
    at = 0
    for q in quoted.rstrip('\n').splitlines():
        if q.strip() in ('...', ''):
            continue
        rx, compared = _line_regex(q.rstrip(), free)
        while at < len(lines):
            m = rx.match(lines[at].rstrip())
            if m and numbers_match(compared, m.groups()):
                break
            at += 1
        assert at < len(lines), f'quoted line not found (in order): {q!r}\nin:\n{actual}'
        assert not NEGATIVE_ZERO.search(lines[at]), f'negative zero printed: {lines[at]!r}'
        at += 1


# ----------------------------------------------------------------------------- registry

def test_every_command_block_is_registered():
    found = {(doc, h, body.splitlines()[0]) for doc in documents()
             for h, tag, body, _ in fenced_blocks(doc=doc) if tag in ('bash', 'python')}

    def listed(block, key):    # a key names its block's file, heading and first line's start
        return block[:2] == key[:2] and block[2].startswith(key[2])
    missing = sorted(b for b in found if not any(listed(b, k) for k in REGISTRY))
    assert not missing, f'command blocks without a test (add them to REGISTRY): {missing}'
    stale = sorted(k for k in REGISTRY if not any(listed(b, k) for b in found))
    assert not stale, f'REGISTRY entries no README or docs block has any more: {stale}'
    # every named test exists
    for where in REGISTRY.values():
        for module, name in re.findall(r'(test_\w+\.py)::(\w+)', where):
            text = open(os.path.join(ros_helpers.TEST_DIR, module)).read()
            assert re.search(rf'^def {name}\(|^def {name}\b', text, re.M), (module, name)


def test_documents_cover_the_readme_and_every_page():
    docs = documents()
    assert docs[0] == 'README.md' and 'docs/learner.md' in docs and 'docs/api.md' in docs
    assert not any('_build' in d for d in docs)


def test_quoted_output_matcher():
    quoted = 'a 1 b 2.50 s\n...\nc ... d 3\n'
    quoted_output_matches(quoted, 'x\na 1  b 9.99 s\ny\nc zzz d 3\n')
    with pytest.raises(AssertionError, match='quoted line not found'):
        quoted_output_matches(quoted, 'a 2 b 2.50 s\nc z d 3\n')
    with pytest.raises(AssertionError, match='negative zero printed'):
        quoted_output_matches('v [ 0.19 0. ]', 'v [ 0.19 -0. ]')
    for line in ('-0.', '-0', '-0.000', 'x -0.00 y'):
        assert NEGATIVE_ZERO.search(line), line
    for line in ('-0.05', '-0.5e-3', '10-0', '0.', 'a-0'):
        assert not NEGATIVE_ZERO.search(line), line


#: Quoted lines and what another BLAS kernel printed for them (measured on an AVX2
#: machine against the README's AVX-512 quotes), and what a real change prints.
KERNEL_PAIRS = [
    ('True objectworld-000 50 theta[:3] = [-0.07546947210055077, 0.8485907439340326, '
     '-1.1317338812083577] code = [1.0, 0.0, 0.0, 0.0, 0.0] n = 4 |S| = 64',
     'True objectworld-000 50 theta[:3] = [-0.075607, 0.848340, -1.1318] '
     'code = [1.0, 0.0, 0.0, 0.0, 0.0] n = 4 |S| = 64'),
    ('objectworld-000          4     1.1610     1.0843     5.6663',
     'objectworld-000          4     1.1608     1.0840     5.6663'),
    ('   t0   12.5460', '   t0   12.5461'),
    ('(6, 2) [ 0.19  1.58 -0.94  1.1  -1.63  0.  ] 6',
     '(6, 2) [ 0.2   1.58 -0.94  1.1  -1.63  0.  ] 6'),
]
REGRESSIONS = [
    ('objectworld-000          4     1.1610     1.0843     5.6663',
     'objectworld-000          4     1.1920     1.0843     5.6663'),      # EVD 2.7 % off
    ('True objectworld-000 50 theta[:3] = [-0.0754694, 0.8485907] n = 4',
     'True objectworld-000 50 theta[:3] = [-0.0854694, 0.8485907] n = 4'),  # 0.01 of 0.85
    ('version 64 tasks', 'version 65 tasks'),                                # integers: exact
    ('(6, 2) [ 0.19  1.58 -0.94  1.1  -1.63  0.  ] 6',
     '(6, 2) [ 0.22  1.58 -0.94  1.1  -1.63  0.  ] 6'),
]


def test_quoted_numbers_tolerance():
    """Kernel-sized differences match; a real change (a few per cent, one count) does not."""
    for quoted, printed in KERNEL_PAIRS:
        quoted_output_matches(quoted, printed)
    for quoted, printed in REGRESSIONS:
        with pytest.raises(AssertionError, match='quoted line not found'):
            quoted_output_matches(quoted, printed)


# ----------------------------------------------------------------------------- ROS-free blocks

def _run_python(code, timeout=300):
    env = dict(os.environ, OPENBLAS_NUM_THREADS='1', PYTHONPATH=os.pathsep.join(
        [ROOT] + [p for p in os.environ.get('PYTHONPATH', '').split(os.pathsep) if p]))
    proc = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def test_core_library_block_output():
    code, = blocks('## The algorithm core as a library', 'python', doc=ALGORITHM)
    quoted = output_after('## The algorithm core as a library', 'import numpy as np',
                          doc=ALGORITHM)
    quoted_output_matches(quoted, _run_python(code))


@pytest.mark.parametrize('change', [('mu=0.1', 'mu=0.12'), ('lam=1e-3', 'lam=2e-3'),
                                    ('20, 16, rng', '19, 16, rng')])
def test_core_library_block_output_refuses_a_changed_input(change):
    """The tolerance that passes another kernel fails the block run with one input changed."""
    code, = blocks('## The algorithm core as a library', 'python', doc=ALGORITHM)
    quoted = output_after('## The algorithm core as a library', 'import numpy as np',
                          doc=ALGORITHM)
    assert change[0] in code
    with pytest.raises(AssertionError, match='quoted line not found'):
        quoted_output_matches(quoted, _run_python(code.replace(*change)))


@pytest.mark.slow
def test_bag_info_and_learn_output(tmp_path):
    head = '# Bags'
    quoted = [b for h, tag, b, _ in fenced_blocks(doc=BAGS) if h == head and tag == ''
              and b.startswith('$ python -m elirl_ros.bag info')]
    assert len(quoted) == 1, 'the bag info / learn output block moved'
    text = quoted[0]
    info_q, learn_q = text.split('\n$ ')
    info_q = info_q.split('\n', 1)[1]
    learn_cmd, learn_q = learn_q.split('\n', 1)
    env = dict(os.environ, OPENBLAS_NUM_THREADS='1')
    info = subprocess.run([sys.executable, '-m', 'elirl_ros.bag', 'info',
                           'bags/objectworld_sample.mcap'], capture_output=True, text=True,
                          cwd=ROOT, env=env, timeout=120)
    assert info.returncode == 0, info.stderr
    quoted_output_matches(info_q, info.stdout)
    assert learn_cmd.startswith('OPENBLAS_NUM_THREADS=1 python -m elirl_ros.bag learn ')
    args = learn_cmd.split()[5:]
    out = tmp_path / 'rewards.json'
    args[args.index('rewards.json')] = str(out)
    learn = subprocess.run([sys.executable, '-m', 'elirl_ros.bag', 'learn', *args],
                           capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)
    assert learn.returncode == 0, learn.stderr
    quoted_output_matches(learn_q.replace('wrote rewards.json', f'wrote {out}'), learn.stdout)


def test_continuous_tasks_block(tmp_path):
    """Offline learning of the continuous sample bag (plain Python) and its params file."""
    head = '# Continuous tasks (AME-IRL)'
    code, = blocks(head, 'bash', doc='docs/continuous.md')
    quoted, = [b for b in blocks(head, '', doc='docs/continuous.md') if b.startswith('$ ')]
    cmd, want = quoted.split('\n', 1)
    assert ' '.join(code.split('\n', 2)[2].replace('\\\n', ' ').split()).startswith(
        ' '.join(cmd[2:].split()))                          # the block's line, run as quoted
    args = cmd.split()[6:]                  # after '$ OPENBLAS_NUM_THREADS=1 python -m ... learn'
    out = tmp_path / 'nav_rewards.json'
    args[args.index('nav_rewards.json')] = str(out)
    env = {k: v for k, v in os.environ.items()
           if k not in ('AMENT_PREFIX_PATH', 'PYTHONPATH', 'LD_LIBRARY_PATH')}
    env['OPENBLAS_NUM_THREADS'] = '1'
    learn = subprocess.run([sys.executable, '-m', 'elirl_ros.bag', 'learn', *args],
                           capture_output=True, text=True, cwd=ROOT, env=env, timeout=300)
    assert learn.returncode == 0, learn.stderr
    quoted_output_matches(want.replace('wrote nav_rewards.json', f'wrote {out}'),
                          learn.stdout)
    # the params file applies under the launch's namespace (it is keyed /**)
    ros_helpers.require_ros()
    proc = subprocess.run(
        [sys.executable, '-m', 'elirl_ros.node.learner', '--smoke', '--ros-args', '-r',
         '__ns:=/cont', '--params-file', 'config/learner_continuous.yaml'],
        capture_output=True, text=True, cwd=ROOT, env=ros_helpers.ros_env(), timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert 'learner up: k=4 mu=0.1 lam=0.1' in proc.stdout + proc.stderr
    assert 'matches no node' not in proc.stdout + proc.stderr


def test_env_block_smoke():
    ros_helpers.require_ros()
    code, = blocks('## Using the environment in your shell', 'bash', doc='docs/setup.md')
    proc = subprocess.run(['bash', '-c', 'set -e\n' + code], capture_output=True, text=True,
                          cwd=ROOT, timeout=120, env=ros_helpers.ros_env())
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert '"ok": true' in proc.stdout, proc.stdout


def test_udp_loopback_profile_block():
    """The block names the installed profile; a learner started after it answers itself."""
    ros_helpers.require_ros2()
    code, = [b for b in blocks('# Persistence and restart', 'bash', doc='docs/persistence.md')
             if 'FASTRTPS_DEFAULT_PROFILES_FILE' in b]
    script = ('set -e\nsource tools/env.sh\n' + code
              + '\necho "profile=$FASTRTPS_DEFAULT_PROFILES_FILE"'
              + '\necho "range=$ROS_AUTOMATIC_DISCOVERY_RANGE"'
              + '\ninstall/elirl_ros/lib/elirl_ros/learner --smoke\n')
    env = ros_helpers.ros_env()
    env.pop('FASTRTPS_DEFAULT_PROFILES_FILE', None)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'    # as a user's shell has it
    proc = subprocess.run(['bash', '-c', script], capture_output=True, text=True,
                          cwd=ROOT, timeout=120, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    profile = re.search(r'^profile=(.*)$', proc.stdout, re.M).group(1)
    assert profile == os.path.join(ros_helpers.INSTALL_DIR, 'elirl_ros', 'share', 'elirl_ros',
                                   'config', 'fastdds_udp_loopback.xml'), profile
    with open(profile) as installed, open(ros_helpers.UDP_LOOPBACK_PROFILE) as source:
        assert installed.read() == source.read()
    assert 'range=SUBNET' in proc.stdout, proc.stdout
    assert '"ok": true' in proc.stdout, proc.stdout


# ----------------------------------------------------------------------------- ROS blocks

@pytest.mark.ros
@pytest.mark.slow
def test_python_publish_example_and_late_subscriber_example():
    ros_helpers.require_ros()
    publish, = blocks('## Sending tasks and demonstrations from Python', 'python', doc=LEARNER)
    late, = blocks('## Rewards a late subscriber can trust', 'python', doc=LEARNER)
    with ros_helpers.spawn_executable('learner', name='learner') as learner:
        assert ros_helpers.wait_until(lambda: 'learner up' in learner.stderr, TIMEOUT), \
            learner.describe()
        pub = ros_helpers.spawn_python(publish, name='README publish example')
        assert pub.finish(TIMEOUT) == 0, pub.describe()
        line = "update: task 'two-states', 1 demos, fit + ELIRL update "
        assert ros_helpers.wait_until(lambda: line in learner.stderr, TIMEOUT), \
            learner.describe()
        assert re.search(r"fit \+ ELIRL update [0-9.]+ s, version 1, 1 tasks", learner.stderr)
        sub = ros_helpers.spawn_python(late, name='README late subscriber example')
        assert sub.finish(TIMEOUT) == 0, sub.describe()
        assert sub.text == ['version 1 tasks 1'], sub.describe()


def _replay_sample(*extra):
    proc = ros_helpers.RosProcess([ros_helpers.executable('replay'),
                                   'bags/objectworld_sample.mcap', *extra], name='replay')
    assert proc.finish(600) == 0, proc.describe()
    return proc


@pytest.mark.ros
@pytest.mark.slow
def test_services_python_block_output(tmp_path):
    """The learner as the README starts it, the sample bag replayed, the block's output."""
    ros_helpers.require_ros()
    code, = blocks('## Services', 'python', doc=LEARNER)
    quoted = output_after('## Services', 'import rclpy', doc=LEARNER)
    kb = str(tmp_path / 'kb')                  # the README's /tmp/kb: nothing left behind
    quoted = quoted.replace('/tmp/kb', kb)
    with ros_helpers.spawn_executable('learner', '--ros-args', '--params-file',
                                      'config/learner.yaml', '-p', f'knowledge_base:={kb}',
                                      name='learner') as learner:
        _replay_sample()
        client = ros_helpers.spawn_python(code, name='README services example')
        assert client.finish(TIMEOUT) == 0, client.describe()
        quoted_output_matches(quoted, '\n'.join(client.text))
        assert learner.proc.poll() is None


@pytest.mark.ros
@pytest.mark.slow
def test_record_and_replay_output(tmp_path):
    """A learner, a recorder and a replay of the Highway bag, as the Bags section says."""
    ros_helpers.require_ros()
    quoted = output_after('# Bags', "# record the learner's four topics (relative names: "
                                    'tasks, demonstrations,', doc=BAGS)
    rec_path = tmp_path / 'run.mcap'
    with ros_helpers.spawn_executable('learner', name='learner'):
        # --count instead of the README's --duration 25: stops as soon as all arrived
        with ros_helpers.spawn_executable('record', rec_path, '--count', 100,
                                          name='record') as rec:
            assert ros_helpers.wait_until(lambda: any('recording' in t for t in rec.text),
                                          TIMEOUT), rec.describe()
            rep = ros_helpers.RosProcess([ros_helpers.executable('replay'),
                                          'bags/highway_sample.mcap', '--wait-for', '2'],
                                         name='replay')
            assert rep.finish(600) == 0, rep.describe()
            assert rec.finish(TIMEOUT) == 0, rec.describe()
    actual = '\n'.join(rep.text + rec.text).replace(str(rec_path), 'run.mcap')
    quoted = quoted.replace('(stopped: duration)', '(stopped: count)')
    quoted_output_matches(quoted, actual)


@pytest.mark.ros
@pytest.mark.slow
def test_make_demo_output(tmp_path):
    """``make demo`` (set-up is a no-op here) and the quoted lines, timings excepted."""
    ros_helpers.require_ros()
    quoted, = [b for h, tag, b, _ in fenced_blocks(doc='docs/demo.md')
               if h == '# What `make demo` does']

    def free(line, k):
        if line.startswith(('objectworld-', 'mean |')):
            return k >= len(_NUM.findall(line)) - 3      # the three timing columns
        return timing(line, k)
    proc = subprocess.run(['make', 'demo', f'DEMO_ARGS=--out {tmp_path}'], cwd=ROOT,
                          capture_output=True, text=True, timeout=900,
                          env=dict(ros_helpers.ros_env(), OPENBLAS_NUM_THREADS='1'))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    quoted_output_matches(quoted, proc.stdout, free)
    assert (tmp_path / 'reward_maps.png').is_file() and (tmp_path / 'evd_vs_tasks.png').is_file()


def test_crossdomain_offline_block(tmp_path):
    """The cross-domain section's offline learning output, as quoted."""
    head = '# Cross-domain groups'
    quoted, = [b for b in blocks(head, '', doc=CROSSDOMAIN) if b.startswith('$ ')]
    cmd, want = quoted.split('\n', 1)
    args = cmd.split()[6:]                  # after '$ OPENBLAS_NUM_THREADS=1 python -m ... learn'
    env = dict(os.environ, OPENBLAS_NUM_THREADS='1')
    learn = subprocess.run([sys.executable, '-m', 'elirl_ros.bag', 'learn', *args],
                           capture_output=True, text=True, cwd=ROOT, env=env, timeout=300)
    assert learn.returncode == 0, learn.stderr
    quoted_output_matches(want, learn.stdout)


@pytest.mark.slow
@pytest.mark.ros2cli
def test_crossdomain_walkthrough():
    """The cross-domain section's commands with the real ``ros2``, as a user types them."""
    ros_helpers.require_ros2()
    code, = blocks('# Cross-domain groups', 'bash', doc=CROSSDOMAIN)
    lines = [ln for ln in code.splitlines() if ln and not ln.startswith(('#', 'source '))]
    learner_cmd, replay_cmd, call_cmd, group_cmd = lines
    assert learner_cmd.endswith(' &')
    args = [os.path.join(ROOT, a) if a.startswith('config/') else a
            for a in shlex.split(learner_cmd[:-2])[1:]]          # relative to the checkout
    proc = ros_helpers.spawn_ros2(*args, name='learner')
    with proc:
        assert ros_helpers.wait_until(lambda: 'learner up' in proc.stderr
                                      or proc.proc.poll() is not None, TIMEOUT), \
            proc.describe()
        assert 'cross_domain' in proc.stderr, proc.describe()
        replay = ros_helpers.run_ros2(*shlex.split(replay_cmd)[1:], timeout=300)
        assert 'replayed 40 messages' in replay.stdout, replay.stdout + replay.stderr
        call = ros_helpers.run_ros2(*shlex.split(call_cmd)[1:], timeout=120)
        assert 'found=True' in call.stdout and "group_id='ow8'" in call.stdout, call.stdout
        theta = call.stdout.split('theta=', 1)[1].split(']', 1)[0]
        assert theta.count(',') + 1 == 50, theta          # the group's own feature space
        joined = ros_helpers.run_ros2(*shlex.split(group_cmd)[1:], timeout=600)
        assert '0 rejected' in joined.stdout, joined.stdout + joined.stderr
        call = ros_helpers.run_ros2('service', 'call', '/get_task_reward',
                                    'elirl_msgs/srv/GetTaskReward', '{task_id: highway-000}',
                                    timeout=120)
        assert "group_id='highway'" in call.stdout, call.stdout


# ----------------------------------------------------------------------------- the tutorial

TUTORIAL = '## Tutorial: five minutes with the learner'


def _bash(command, timeout=600):
    """Run one tutorial command line in bash, as a user's shell would; return its stdout."""
    proc = subprocess.run(['bash', '-c', command], capture_output=True, text=True, cwd=ROOT,
                          env=ros_helpers.ros_env(), timeout=timeout, start_new_session=True)
    assert proc.returncode == 0, (command, proc.stdout[-3000:], proc.stderr[-3000:])
    return proc.stdout


def _list_field(text, name):
    """Return the numbers of ``name=[...]`` in a printed ROS message (the first one)."""
    m = re.search(rf'\b{name}=\[([^\]]*)\]', text)
    assert m, (name, text[-2000:])
    return [float(x) for x in m.group(1).split(',') if x.strip()]


@pytest.mark.slow
@pytest.mark.ros2cli
def test_tutorial():
    """The README's tutorial, its four steps as written (RViz: the file it opens)."""
    ros_helpers.require_ros2()
    start, replay, query, rviz, echo = blocks(TUTORIAL, 'bash')
    assert start.strip() == 'ros2 run elirl_ros learner'
    learner = ros_helpers.spawn_ros2(*shlex.split(start)[1:], name='learner')
    with learner:
        assert ros_helpers.wait_until(lambda: 'learner up' in learner.stderr
                                      or learner.proc.poll() is not None, TIMEOUT), \
            learner.describe()
        quoted_output_matches(output_after(TUTORIAL, start.strip()), learner.stderr)
        # 2. replay
        out = _bash(replay.strip())
        quoted_output_matches(output_after(TUTORIAL, replay.strip()), out)
        # 3. query
        listed_cmd, get_cmd = query.strip().splitlines()
        listed = _bash(listed_cmd, timeout=120)
        assert listed.count("'objectworld-0") == 16, listed
        got = _bash(get_cmd, timeout=120)
        assert "found=True, message='fitted by MaxEntIRL(hessian=covariance)'" in got, got
        assert 'version=64' in got, got
        assert len(_list_field(got, 'theta')) == 50 and len(_list_field(got, 'code')) == 5
        assert len(_list_field(got, 'state_rewards')) == 64
        # 4. RViz: the configuration it opens is installed; the map it shows is published
        assert rviz.split()[:2] == ['rviz2', '-d'], rviz
        path = _bash(f'echo {rviz.split(None, 2)[2]}', timeout=60).strip()
        assert os.path.isfile(path), path
        assert path.startswith(ros_helpers.INSTALL_DIR), path
        shown = _bash(echo.replace('\\\n', ' '), timeout=120)
        quoted_output_matches(output_after(TUTORIAL, echo.splitlines()[0]), shown)
        assert learner.proc.poll() is None, learner.describe()


def test_domain_id_block():
    """The setup page's ``export ROS_DOMAIN_ID`` is the one ``make demo`` then uses."""
    code, = blocks('## Keeping your nodes apart: `ROS_DOMAIN_ID`', 'bash', doc='docs/setup.md')
    probe = ('import os; from elirl_ros.demo import demo_domain_id; '
             "print(demo_domain_id(None, os.environ.get('ROS_DOMAIN_ID'))[0])")
    env = {k: v for k, v in os.environ.items() if k != 'ROS_DOMAIN_ID'}
    env['PYTHONPATH'] = os.pathsep.join([ROOT] + [p for p in os.environ.get(
        'PYTHONPATH', '').split(os.pathsep) if p])
    proc = subprocess.run(['bash', '-c', code + f'\n{shlex.quote(sys.executable)} -c '
                           + shlex.quote(probe)], capture_output=True, text=True, cwd=ROOT,
                          env=env, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == '77', proc.stdout


def test_setup_page_install_block_is_the_readmes():
    """The setup page repeats the README's real-install commands, unchanged."""
    head = '## On a real ROS 2 Jazzy install'
    assert blocks(head, 'bash', doc='docs/setup.md') == blocks(head, 'bash')


def test_experiments_usage_line_names_every_experiment():
    """The experiments page's usage line lists exactly the command line's experiments."""
    code, = blocks('# Experiments and results', 'bash', doc='docs/experiments.md')
    listed = code.split('python -m elirl_ros.experiments ', 1)[1].split()[0].split('|')
    proc = subprocess.run([sys.executable, '-m', 'elirl_ros.experiments', '--help'],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr
    choices = re.search(r'\{([a-z_,]+)\}', proc.stdout).group(1).split(',')
    assert sorted(listed) == sorted(choices), (listed, choices)
    options = set(re.findall(r'(--[a-z][a-z-]+)', proc.stdout)) - {'--help'}
    assert options <= set(re.findall(r'(--[a-z][a-z-]+)', code)), options


def test_demo_usage_line_names_every_option():
    """The demo page's usage line lists exactly the options of ``python -m elirl_ros.demo``."""
    with open(os.path.join(ROOT, 'docs', 'demo.md')) as f:
        text = f.read()
    usage = text.split('`python -m elirl_ros.demo ', 1)[1].split('`', 1)[0]
    listed = set(re.findall(r'(--[a-z][a-z-]+)', usage))
    proc = subprocess.run([sys.executable, '-m', 'elirl_ros.demo', '--help'],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr
    options = proc.stdout.split('options:', 1)[1]
    assert listed == set(re.findall(r'^\s+(--[a-z][a-z-]+)', options, re.M)) - {'--help'}, \
        (listed, options)
