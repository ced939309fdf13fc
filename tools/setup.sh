#!/usr/bin/env bash
# Idempotent set-up of elirl_ros's development environment (called by `make setup`).
#
#   1. check   : python3 3.11, cmake, a C/C++ compiler
#   2. venv    : .venv with the pinned wheels (requirements.txt + constraints.txt)
#   3. fixcmake: rewrite the wheels' build-machine Python paths (tools/fix_wheel_cmake.py)
#   4. build   : colcon build --symlink-install of elirl_msgs (msg_schemas/) and
#                elirl_ros (.) into install/
#   5. ros2cli : when ../shared/ros2cli exists (the CI/workspace layout; override
#                with ELIRL_ROS2CLI=DIR, disable with ELIRL_ROS2CLI=none), install the
#                real `ros2` command line, launch and launch_testing into .venv with
#                its install.sh (a test tool only, never a dependency; idempotent,
#                its own stamp). Without it the tests that need `ros2` skip and say so.
#   6. rosbag2 : when ../shared/rosbag2 exists (ELIRL_ROSBAG2=DIR or none), the real
#                `ros2 bag`, built once per machine into ~/.cache/elirl_ros (a test
#                tool: .venv/opt/rosbag2 links to it; source its local_setup.bash).
#
# Steps 2-3 are skipped when .venv/.elirl-stamp holds the hash of the pins and the
# interpreter; step 4 when install/.elirl-stamp holds the hash of the message
# sources, the package metadata, the data files and the venv stamp. Python sources
# need no rebuild: --symlink-install links the elirl_ros package directory.
# Each step logs to log/setup-<step>.log; on failure the step, its exit code and
# the log's tail are printed. FORCE=1 ignores the stamps.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PYTHON="${PYTHON:-python3}"
VENV="$ROOT/.venv"
LOG="$ROOT/log"

# The interpreter that creates .venv must not be .venv's own: with tools/env.sh
# sourced, `python3` is .venv/bin/python3, and make_venv deletes .venv first (a
# pin change then destroyed the venv and failed with "No such file or
# directory"). Such a PYTHON is replaced by the interpreter the venv was made from.
base_python() {
    local p
    p="$(command -v "$PYTHON" 2>/dev/null)" || { printf '%s' "$PYTHON"; return 0; }
    case "$p" in
        "$VENV"/*)
            p="$(sed -n 's/^executable = //p' "$VENV/pyvenv.cfg" 2>/dev/null || true)"
            [ -n "$p" ] || p="$(readlink -f "$(command -v "$PYTHON")")" ;;
    esac
    printf '%s' "$p"
}
PYTHON="$(base_python)"
if [ "${1:-}" = "--print-python" ]; then    # what the steps below would use (tests)
    printf '%s\n' "$PYTHON"
    exit 0
fi
mkdir -p "$LOG"

# Several shells (people, helpers, CI) may run `make` in one tree at once.
exec 9>"$LOG/setup.lock"
flock 9

say() { printf '[setup] %s\n' "$*"; }
trap 'echo "[setup] FAILED: tools/setup.sh line $LINENO: $BASH_COMMAND (exit $?)" >&2' ERR

# step NAME DESCRIPTION CMD...: run CMD with output to log/setup-NAME.log.
step() {
    local name="$1" what="$2"
    shift 2
    local log="$LOG/setup-$name.log" t0=$SECONDS rc=0
    say "$name: $what"
    "$@" >"$log" 2>&1 || rc=$?
    if [ "$rc" -ne 0 ]; then
        {
            echo "[setup] FAILED step '$name' ($what), exit code $rc."
            echo "[setup] command: $*"
            echo "[setup] last 40 lines of $log:"
            tail -n 40 "$log" | sed 's/^/    /'
        } >&2
        exit "$rc"
    fi
    say "$name: done in $((SECONDS - t0)) s (log: ${log#"$ROOT"/})"
}

hash_files() { cat "$@" | sha256sum | cut -c1-16; }

# kit_stamp KIT TREE: a cheap stamp of a test kit in ../shared (the venv's hash, the
# kit's installer and TREE's file names, sizes and times; no file is read), so that
# a no-op set-up need not run the kit's own check, which hashes every file.
kit_stamp() {
    { echo "$venv_hash"; cat "$1/install.sh";
      find "$2" -type f -printf '%P %s %T@\n' | LC_ALL=C sort; } | sha256sum | cut -c1-16
}

check_tools() {
    # (functions run by step() are in an `||` context, where set -e is off:
    # every command that can fail checks its status explicitly)
    "$PYTHON" - <<'EOF' || return 1
import sys
if sys.version_info[:2] != (3, 11):
    sys.exit(f'need CPython 3.11 (the pinned ROS Jazzy wheels are cp311); '
             f'{sys.executable} is {sys.version.split()[0]}. Set PYTHON=/path/to/python3.11')
import sysconfig, os
inc = sysconfig.get_paths()['include']
if not os.path.exists(os.path.join(inc, 'Python.h')):
    sys.exit(f'Python headers missing: {inc}/Python.h (install python3.11-dev)')
print(sys.executable, sys.version.split()[0], inc)
EOF
    for tool in cmake cc c++ make; do
        command -v "$tool" >/dev/null || { echo "missing tool: $tool (apt-get install cmake build-essential)"; return 1; }
    done
    cmake --version | head -n 1 || return 1
}

make_venv() {
    rm -rf "$VENV" || return 1
    "$PYTHON" -m venv "$VENV" || return 1
    "$VENV/bin/python" -m pip install --disable-pip-version-check \
        -r requirements.txt -c constraints.txt || return 1
    "$VENV/bin/python" -m pip check || true   # report only: the ROS wheels' metadata is loose
}

colcon_build() {
    # shellcheck source=tools/env.sh
    source "$ROOT/tools/env.sh" || return 1
    colcon --log-base "$LOG/colcon" build --symlink-install \
        --paths msg_schemas . \
        --build-base build --install-base install \
        --event-handlers console_direct- console_cohesion+ \
        --cmake-args -DBUILD_TESTING=OFF -DCMAKE_BUILD_TYPE=Release
}

T0=$SECONDS
[ "${FORCE:-0}" = 1 ] && rm -f "$VENV/.elirl-stamp" "$ROOT/install/.elirl-stamp"

step check "python3, cmake and a compiler" check_tools

venv_hash="$( { cat requirements.txt constraints.txt tools/fix_wheel_cmake.py;
                "$PYTHON" -c 'import sys; print(sys.version)'; } | sha256sum | cut -c1-16)"
if [ "$(cat "$VENV/.elirl-stamp" 2>/dev/null)" = "$venv_hash" ]; then
    say "venv: up to date (.venv, pins $venv_hash)"
else
    rm -rf "$ROOT/build" "$ROOT/install"
    step venv "create .venv with the pinned wheels (pip; uses ~/.cache/pip)" make_venv
    step fixcmake "rewrite build-machine Python include paths in the wheels' CMake files" \
        "$VENV/bin/python" tools/fix_wheel_cmake.py "$VENV"
    echo "$venv_hash" >"$VENV/.elirl-stamp"
fi

build_paths=()
for p in msg_schemas package.xml setup.py setup.cfg resource config launch bags; do
    if [ -e "$p" ]; then build_paths+=("$p"); fi
done
build_inputs=$(find "${build_paths[@]}" -type f ! -name '*.pyc' | LC_ALL=C sort)
# shellcheck disable=SC2086
build_hash="$( { echo "$venv_hash"; echo "$build_inputs"; cat $build_inputs; } \
    | sha256sum | cut -c1-16)"
if [ "$(cat "$ROOT/install/.elirl-stamp" 2>/dev/null)" = "$build_hash" ] \
        && [ -e "$ROOT/install/elirl_ros/lib/elirl_ros/learner" ]; then
    say "build: up to date (install/, inputs $build_hash)"
else
    rm -f "$ROOT/install/.elirl-stamp"
    step build "colcon build elirl_msgs + elirl_ros into install/" colcon_build
    echo "$build_hash" >"$ROOT/install/.elirl-stamp"
fi
ros2cli_dir="${ELIRL_ROS2CLI:-$ROOT/../shared/ros2cli}"
if [ "$ros2cli_dir" = none ]; then
    say "ros2cli: skipped (ELIRL_ROS2CLI=none)"
elif [ -x "$ros2cli_dir/install.sh" ] && [ -d "$ros2cli_dir/src" ]; then
    # The kit's own stamp check hashes every source file and runs its verification
    # (ros2 extensions, three launch files, a pytest collection): ~4 s. A no-op
    # set-up skips the kit when this stamp (the venv's, the installer's bytes and the
    # sources' names, sizes and times) is unchanged and the kit's own stamp is there.
    ros2cli_hash="$(kit_stamp "$ros2cli_dir" "$ros2cli_dir/src")"
    if [ "$(cat "$VENV/.elirl-ros2cli-stamp" 2>/dev/null)" = "$ros2cli_hash" ] \
            && [ -s "$VENV/.ros2cli-stamp" ] && [ -x "$VENV/bin/ros2" ]; then
        say "ros2cli: up to date (.venv, kit $ros2cli_hash)"
    else
        rm -f "$VENV/.elirl-ros2cli-stamp"
        step ros2cli "ros2 command line, launch, launch_testing from $ros2cli_dir (test tool)" \
            bash "$ros2cli_dir/install.sh" "$ROOT" "$ros2cli_dir/src"
        echo "$ros2cli_hash" >"$VENV/.elirl-ros2cli-stamp"
    fi
else
    say "ros2cli: $ros2cli_dir not found; tests that need the ros2 command will skip"
fi
# 6. rosbag2: the real `ros2 bag` (C++, built from source against .venv in ~10 min on
#    2 cores) when ../shared/rosbag2 exists (override with ELIRL_ROSBAG2=DIR, disable
#    with ELIRL_ROSBAG2=none); a test tool, like ros2cli. It is built once per machine
#    into a cache outside the checkout keyed by the kit's own content stamp and the
#    venv's pins (ELIRL_KIT_CACHE, default ~/.cache/elirl_ros), so a fresh clone only
#    links it (.venv/opt/rosbag2 -> the cache) and runs the kit's check (a few s).
rosbag2_dir="${ELIRL_ROSBAG2:-$ROOT/../shared/rosbag2}"
if [ "$rosbag2_dir" = none ]; then
    say "rosbag2: skipped (ELIRL_ROSBAG2=none)"
elif [ -x "$rosbag2_dir/install.sh" ] && [ -d "$rosbag2_dir/src" ] && [ -x "$VENV/bin/ros2" ]; then
    rosbag2_quick="$(kit_stamp "$rosbag2_dir" "$rosbag2_dir")"
    if [ "$(cat "$VENV/.elirl-rosbag2-stamp" 2>/dev/null)" = "$rosbag2_quick" ] \
            && [ -s "$VENV/opt/rosbag2/.rosbag2-stamp" ]; then
        say "rosbag2: up to date (.venv/opt/rosbag2 -> $(readlink "$VENV/opt/rosbag2"))"
    else
        rm -f "$VENV/.elirl-rosbag2-stamp"
        rosbag2_key="$( { echo "$venv_hash"; "$PYTHON" -c 'import sys; print(sys.version)';
                          (cd "$rosbag2_dir" && find . -type f | LC_ALL=C sort \
                               | xargs -d '\n' sha256sum); } | sha256sum | cut -c1-16)"
        cache="${ELIRL_KIT_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/elirl_ros}/rosbag2-$rosbag2_key"
        mkdir -p "$cache" "$VENV/opt"
        step rosbag2 "ros2 bag (rosbag2 + MCAP plugin) from $rosbag2_dir into $cache (test tool; first build ~10 min)" \
            bash "$rosbag2_dir/install.sh" "$ROOT" "$rosbag2_dir/src" "$cache"
        if [ -e "$VENV/opt/rosbag2" ] && [ ! -L "$VENV/opt/rosbag2" ]; then
            rm -rf "$VENV/opt/rosbag2"        # an install made inside the venv by hand
        fi
        ln -sfn "$cache" "$VENV/opt/rosbag2"
        echo "$rosbag2_quick" >"$VENV/.elirl-rosbag2-stamp"
    fi
else
    say "rosbag2: $rosbag2_dir not found (or no ros2 command line); tests that need ros2 bag will skip"
fi
say "environment ready in $((SECONDS - T0)) s; use it with: source tools/env.sh"
