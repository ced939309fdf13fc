"""
Every entry point that learns runs with one BLAS thread unless told otherwise.

Live replay equals offline learning bit for bit only with the same BLAS
threading in both processes, so the learner executable, ``python -m
elirl_ros.bag`` and ``python -m elirl_ros.demo`` set ``OPENBLAS_NUM_THREADS``,
``OMP_NUM_THREADS`` and ``MKL_NUM_THREADS`` to 1 (``os.environ.setdefault``)
before numpy is loaded. Each test starts a real process with those variables
unset and a ``sitecustomize`` probe that, at exit, records the variables and
the thread count the loaded OpenBLAS reports.
"""

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
VARS = ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS')
LEARNER = os.path.join(ROOT, 'install', 'elirl_ros', 'lib', 'elirl_ros', 'learner')

PROBE = r'''
import atexit
import json
import os
import sys


def _elirl_blas_probe():
    numpy_loaded = 'numpy' in sys.modules
    threads = None
    try:
        import ctypes
        import glob
        import numpy
        libs = os.path.join(os.path.dirname(numpy.__file__), os.pardir, 'numpy.libs')
        for lib in sorted(glob.glob(os.path.join(libs, '*openblas*.so*'))):
            handle = ctypes.CDLL(lib)
            for name in ('scipy_openblas_get_num_threads64_', 'openblas_get_num_threads64_',
                         'openblas_get_num_threads'):
                if hasattr(handle, name):
                    threads = int(getattr(handle, name)())
                    break
    except Exception:                 # the probe must never change the exit status
        pass
    with open(os.environ['ELIRL_BLAS_PROBE_OUT'], 'w') as f:
        json.dump({'numpy_loaded': numpy_loaded, 'threads': threads,
                   'env': {v: os.environ.get(v) for v in
                           ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS')}}, f)


atexit.register(_elirl_blas_probe)
'''


def run_probed(tmp_path, cmd, **env_set):
    """Run ``cmd`` with the BLAS variables unset (plus ``env_set``); return the probe's record."""
    probe_dir = tmp_path / 'probe'
    probe_dir.mkdir()
    (probe_dir / 'sitecustomize.py').write_text(PROBE)
    out = tmp_path / 'probe.json'
    env = {k: v for k, v in os.environ.items() if k not in VARS}
    env.update(env_set)
    env['PYTHONPATH'] = os.pathsep.join(
        [str(probe_dir), ROOT] + [p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p])
    env['ELIRL_BLAS_PROBE_OUT'] = str(out)
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert out.is_file(), 'the sitecustomize probe did not run:\n' + proc.stderr
    return json.loads(out.read_text())


def check_one_thread(record):
    assert record['numpy_loaded'], 'the entry point did not load numpy'
    assert record['env'] == {v: '1' for v in VARS}
    if record['threads'] is not None:    # numpy's bundled OpenBLAS found
        assert record['threads'] == 1


@pytest.mark.parametrize('module', ['elirl_ros.bag', 'elirl_ros.demo'])
def test_cli_uses_one_blas_thread(tmp_path, module):
    check_one_thread(run_probed(tmp_path, [sys.executable, '-m', module, '--help']))


def test_learner_module_uses_one_blas_thread(tmp_path):
    # What the console script does before calling main(): import the module.
    check_one_thread(run_probed(tmp_path, [sys.executable, '-c',
                                           'import elirl_ros.node.learner']))


def test_caller_choice_is_kept(tmp_path):
    record = run_probed(tmp_path, [sys.executable, '-m', 'elirl_ros.bag', '--help'],
                        OPENBLAS_NUM_THREADS='2')
    assert record['env'] == {'OPENBLAS_NUM_THREADS': '2', 'OMP_NUM_THREADS': '1',
                             'MKL_NUM_THREADS': '1'}


def test_importing_the_bag_package_loads_no_numpy():
    # The precondition of the above for ``-m elirl_ros.bag``: the package's
    # __init__ runs before __main__ and must not load numpy.
    code = 'import sys, elirl_ros.bag; assert "numpy" not in sys.modules, "numpy loaded"'
    proc = subprocess.run([sys.executable, '-c', code], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr


@pytest.mark.ros
def test_installed_learner_uses_one_blas_thread(tmp_path):
    pytest.importorskip('rclpy', reason='needs the dev env (rclpy)')
    if not os.access(LEARNER, os.X_OK):
        pytest.skip(f'learner executable not installed ({LEARNER}); run make setup')
    # ``--help`` runs the console script's entry point: import, rclpy, argparse.
    check_one_thread(run_probed(tmp_path, [LEARNER, '--help']))
