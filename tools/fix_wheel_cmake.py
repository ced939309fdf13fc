#!/usr/bin/env python3
"""
Rewrite build-machine Python paths in the ROS wheels' exported CMake files.

The ros-jazzy-* wheels are built in a manylinux container whose Python lives in
``/opt/python/cp311-cp311``. Their exported ``*__rosidl_generator_pyExport.cmake``
files name that interpreter's include directory and its numpy include directory
in ``INTERFACE_INCLUDE_DIRECTORIES``; CMake refuses to generate a build that
links against a target with a non-existent include path, so building any
interface package (elirl_msgs) against the wheels fails until those paths are
rewritten to this interpreter's include dir and numpy's include dir.

Idempotent: a second run finds nothing to rewrite. Run it with the venv's
Python (``.venv/bin/python tools/fix_wheel_cmake.py``) so that ``sys.prefix``,
the include dir and numpy are those of the venv.

Usage: fix_wheel_cmake.py [PREFIX]   (PREFIX defaults to sys.prefix)
"""

import os
import re
import sys
import sysconfig

# /opt/python/cp311-cp311/include/python3.11 and
# /opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include
_NUMPY_INC = re.compile(
    r'/opt/python/cp3\d+-cp3\d+t?/lib/python3\.\d+/site-packages/numpy/(?:_core|core)/include')
_PY_INC = re.compile(r'/opt/python/cp3\d+-cp3\d+t?/include/python3\.\d+t?')


def rewrite(text, py_include, numpy_include):
    """
    Return ``text`` with the build machine's include paths replaced.

    Parameters
    ----------
    text : str
        Contents of one CMake file.
    py_include, numpy_include : str
        This interpreter's include directory and numpy's include directory.

    Returns
    -------
    str
        The rewritten text (identical to ``text`` when nothing matched).

    """
    text = _NUMPY_INC.sub(lambda m: numpy_include, text)
    return _PY_INC.sub(lambda m: py_include, text)


def main(argv=None):
    """Rewrite every affected CMake file under ``PREFIX/share``; print a summary."""
    argv = sys.argv[1:] if argv is None else argv
    prefix = argv[0] if argv else sys.prefix
    import numpy  # imported here: the module docstring must load without numpy

    py_include = sysconfig.get_paths()['include']
    numpy_include = numpy.get_include()
    for path in (py_include, numpy_include):
        if not os.path.isdir(path):
            raise SystemExit(f'fix_wheel_cmake: include dir {path!r} does not exist')
    share = os.path.join(prefix, 'share')
    if not os.path.isdir(share):
        raise SystemExit(f'fix_wheel_cmake: {share!r} is not a directory; '
                         'expected the venv prefix that holds the ROS wheels')
    changed = scanned = 0
    for root, _dirs, files in os.walk(share):
        for name in files:
            if not name.endswith('.cmake'):
                continue
            path = os.path.join(root, name)
            scanned += 1
            with open(path, encoding='utf-8') as f:
                text = f.read()
            if '/opt/python/' not in text:
                continue
            new = rewrite(text, py_include, numpy_include)
            if new != text:
                with open(path, 'w', encoding='utf-8') as f:
                    f.write(new)
                changed += 1
    print(f'fix_wheel_cmake: scanned {scanned} CMake files under {share}, '
          f'rewrote {changed} (python include {py_include}, numpy include {numpy_include})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
