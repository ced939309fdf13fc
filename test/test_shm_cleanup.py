"""
The test run's start-up clean-up of Fast DDS shared memory (no ROS needed).

A Fast DDS port file that a killed process created and never sized (0 bytes, no
``_el`` lock file) made every later participant picking that port spin-wait in
``rclpy.create_node`` for good (seen on the development machine; gdb:
``SharedMemGlobal::open_port_internal``), so ROS tests hung. conftest removes such
files at the start of every run, and only such files: never a sized segment, a lock
file, a file some process has open, or a fresh one (whose creator may be sizing it).
"""

import os
import subprocess
import sys
import time

import conftest


def _touch(path, size, age_s):
    with open(path, 'wb') as f:
        f.write(b'\0' * size)
    t = time.time() - age_s
    os.utime(path, (t, t))
    return str(path)


def test_only_old_unsized_unheld_fast_dds_files_are_removed(tmp_path):
    stale = _touch(tmp_path / 'fastrtps_port7010', 0, 300)
    stale_1 = _touch(tmp_path / 'fastrtps_4e530bf6b7abcf04', 1, 300)
    fresh = _touch(tmp_path / 'fastrtps_port7011', 0, 1)
    sized = _touch(tmp_path / 'fastrtps_port7012', 52400, 300)
    lock = _touch(tmp_path / 'fastrtps_port7013_el', 0, 300)
    other = _touch(tmp_path / 'sem.fastrtps_port7014_mutex', 0, 300)
    held = _touch(tmp_path / 'fastrtps_port7015', 0, 300)
    holder = subprocess.Popen([sys.executable, '-c',
                               'import sys, time\nf = open(sys.argv[1], "rb")\n'
                               'print("open", flush=True)\ntime.sleep(60)\n', held],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == 'open'
        removed = conftest._remove_unsized_shm(str(tmp_path), min_age_s=30.0)
    finally:
        holder.kill()
        holder.wait()
    assert sorted(removed) == sorted([stale, stale_1])
    for path in (fresh, sized, lock, other, held):
        assert os.path.exists(path), path
    for path in (stale, stale_1):
        assert not os.path.exists(path), path
    # the holder is gone: the last one goes on the next run
    assert conftest._remove_unsized_shm(str(tmp_path), min_age_s=30.0) == [held]
