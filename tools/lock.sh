#!/usr/bin/env bash
# Regenerate constraints.txt: resolve requirements.txt in a scratch venv and freeze it.
# The egg-info entries that ROS wheels install for their inner Python packages
# (rclpy, std_msgs, ...) are not PyPI distributions and are left out.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PYTHON="${PYTHON:-python3}"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
"$PYTHON" -m venv "$tmp/venv"
"$tmp/venv/bin/python" -m pip install -q --disable-pip-version-check -r "$ROOT/requirements.txt"
"$tmp/venv/bin/python" -m pip freeze --disable-pip-version-check >"$tmp/freeze.txt"
"$PYTHON" - "$tmp/freeze.txt" "$ROOT/constraints.txt" <<'PYEOF'
import re
import sys

src, dst = sys.argv[1:]
lines = [ln.strip() for ln in open(src) if ln.strip() and not ln.startswith('#')]


def norm(name):
    return re.sub(r'[-_.]+', '-', name).lower()


names = {norm(ln.split('==')[0]) for ln in lines}
keep = [ln for ln in lines
        if norm(ln.split('==')[0]).startswith('ros-')
        or 'ros-' + norm(ln.split('==')[0]) not in names]
header = (
    '# Full resolved pin set for .venv (pip freeze of a working environment), used as\n'
    '#   pip install -r requirements.txt -c constraints.txt\n'
    '# Regenerate after changing requirements.txt:  make lock\n'
    '# (egg-info entries the ROS wheels install for their inner Python packages, e.g.\n'
    '# `rclpy`, `std_msgs`, are left out: they are not separate PyPI distributions.)\n')
with open(dst, 'w') as f:
    f.write(header + '\n'.join(keep) + '\n')
print(f'wrote {dst}: {len(keep)} pins')
PYEOF
