# Source this file (bash or zsh) to use elirl_ros's development environment:
#
#     source tools/env.sh
#
# It activates .venv (ROS 2 Jazzy from PyPI wheels) and overlays the colcon
# install/ tree (elirl_msgs, elirl_ros) the way `source install/setup.bash` would
# on a real ROS install. `make setup` creates both. Safe to source repeatedly.
#
# What it sets and why:
#   AMENT_PREFIX_PATH   install/elirl_ros : install/elirl_msgs : .venv
#                       (.venv is an ament prefix: the wheels install share/<pkg>/)
#   CMAKE_PREFIX_PATH   install/elirl_msgs : .venv (for building interface packages)
#   PYTHONPATH          the install/ trees' site-packages (elirl_msgs Python code) and
#                       build/elirl_ros (elirl_ros itself, see below)
#   LD_LIBRARY_PATH     install/elirl_msgs/lib, .venv/lib and the wheels' ros_*.libs
#   _ROS_WHEELS_BOOTSTRAP_COMPLETE=1
#                       the wheels' .pth hook otherwise re-executes every Python
#                       start once to set LD_LIBRARY_PATH; we set it ourselves.
#   ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (unless already set)
#   RMW_IMPLEMENTATION=rmw_fastrtps_cpp (the only RMW the wheels ship)
#   ROS_DISTRO=jazzy, ROS_VERSION=2 (unless already set), as a ROS install's setup
#                       script sets them: `ros2 bag record` writes ROS_DISTRO into a
#                       bag's metadata (and warns when it is empty), ros2cli reads it

if [ -n "${BASH_SOURCE:-}" ]; then
    _elirl_here="${BASH_SOURCE[0]}"
elif [ -n "${ZSH_VERSION:-}" ]; then
    # shellcheck disable=SC2296
    _elirl_here="${(%):-%x}"
else
    _elirl_here="$0"
fi
ELIRL_ROOT="$(cd "$(dirname "$_elirl_here")/.." && pwd)"
export ELIRL_ROOT
unset _elirl_here

_elirl_venv="$ELIRL_ROOT/.venv"
if [ ! -x "$_elirl_venv/bin/python" ]; then
    echo "tools/env.sh: $_elirl_venv does not exist yet; run 'make setup' first" >&2
fi

# _elirl_prepend VAR DIR: put DIR in front of $VAR unless it is already there.
_elirl_prepend() {
    eval "_elirl_cur=\"\${$1:-}\""
    case ":$_elirl_cur:" in
        *":$2:"*) ;;
        *) if [ -n "$_elirl_cur" ]; then eval "export $1=\"\$2:\$_elirl_cur\""
           else eval "export $1=\"\$2\""; fi ;;
    esac
    unset _elirl_cur
}

export VIRTUAL_ENV="$_elirl_venv"
_elirl_prepend PATH "$_elirl_venv/bin"

# Library dirs of the wheels (what ros_wheels_bootstrapper would compute).
for _elirl_d in "$_elirl_venv"/lib/python3*/site-packages/ros_*.libs; do
    if [ -d "$_elirl_d" ]; then _elirl_prepend LD_LIBRARY_PATH "$_elirl_d"; fi
done
_elirl_prepend LD_LIBRARY_PATH "$_elirl_venv/lib"
export _ROS_WHEELS_BOOTSTRAP_COMPLETE=1

_elirl_prepend AMENT_PREFIX_PATH "$_elirl_venv"
_elirl_prepend CMAKE_PREFIX_PATH "$_elirl_venv"
for _elirl_pkg in elirl_msgs elirl_ros; do
    _elirl_p="$ELIRL_ROOT/install/$_elirl_pkg"
    _elirl_prepend AMENT_PREFIX_PATH "$_elirl_p"
    if [ "$_elirl_pkg" = elirl_msgs ]; then _elirl_prepend CMAKE_PREFIX_PATH "$_elirl_p"; fi
    _elirl_prepend LD_LIBRARY_PATH "$_elirl_p/lib"
    for _elirl_d in "$_elirl_p"/lib/python3*/site-packages; do
        if [ -d "$_elirl_d" ]; then _elirl_prepend PYTHONPATH "$_elirl_d"; fi
    done
done
# colcon --symlink-install of an ament_python package: the package (a symlink to
# the source directory) and its egg-info live in build/elirl_ros (colcon's
# pythonpath_develop hook); the console scripts find their entry points there.
_elirl_prepend PYTHONPATH "$ELIRL_ROOT/build/elirl_ros"
unset _elirl_d _elirl_p _elirl_pkg _elirl_venv

export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export RMW_IMPLEMENTATION="${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}"
export ROS_DISTRO="${ROS_DISTRO:-jazzy}"
export ROS_VERSION="${ROS_VERSION:-2}"
