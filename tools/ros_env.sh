# shellcheck shell=sh
# Environment for running egoallo_ros against the PyPI ROS 2 Jazzy wheels in a venv, with DDS
# confined to loopback. Source it (POSIX sh or bash) from the repository root:
#
#     . tools/ros_env.sh            # uses $VIRTUAL_ENV, else ./.venv
#
# Why each variable:
#   AMENT_PREFIX_PATH            ament_index (get_package_share_directory, rosidl) finds the venv
#   LD_LIBRARY_PATH              the wheels' shared libs (venv/lib, site-packages/ros_*.libs);
#   _ROS_WHEELS_BOOTSTRAP_COMPLETE  with LD_LIBRARY_PATH set, stops the wheels' .pth hook from
#                                re-exec'ing every Python process to set it
#   RMW_IMPLEMENTATION           the only RMW on PyPI
#   FASTRTPS_DEFAULT_PROFILES_FILE / FASTDDS_DEFAULT_PROFILES_FILE  loopback-only profile
#   ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, ROS_STATIC_PEERS=""  no discovery off the host
#   ROS_DOMAIN_ID                per run (1..101, from the shell's pid) unless already set, so
#                                concurrent runs on one host do not see each other
# PYTHONPATH is not needed: the wheels install into the venv's site-packages.

if [ -n "${BASH_SOURCE:-}" ]; then
    EGOALLO_ROOT="$(cd "$(dirname "${BASH_SOURCE}")/.." && pwd)"
else
    EGOALLO_ROOT="${EGOALLO_ROOT:-$(pwd)}"
fi
export EGOALLO_ROOT

if [ -z "${VIRTUAL_ENV:-}" ]; then
    VIRTUAL_ENV="$EGOALLO_ROOT/.venv"
fi
export VIRTUAL_ENV
case ":$PATH:" in
    *":$VIRTUAL_ENV/bin:"*) ;;
    *) PATH="$VIRTUAL_ENV/bin:$PATH" ;;
esac
export PATH

export AMENT_PREFIX_PATH="$VIRTUAL_ENV"

_egoallo_ld="$VIRTUAL_ENV/lib"
for _egoallo_d in "$VIRTUAL_ENV"/lib/python3*/site-packages/ros_*.libs; do
    [ -d "$_egoallo_d" ] && _egoallo_ld="$_egoallo_ld:$_egoallo_d"
done
case ":${LD_LIBRARY_PATH:-}:" in
    *":$VIRTUAL_ENV/lib:"*) ;;
    *) LD_LIBRARY_PATH="$_egoallo_ld${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}" ;;
esac
export LD_LIBRARY_PATH
export _ROS_WHEELS_BOOTSTRAP_COMPLETE=1
unset _egoallo_ld _egoallo_d

export RMW_IMPLEMENTATION=rmw_fastrtps_cpp
export FASTRTPS_DEFAULT_PROFILES_FILE="$EGOALLO_ROOT/config/fastdds_loopback.xml"
export FASTDDS_DEFAULT_PROFILES_FILE="$FASTRTPS_DEFAULT_PROFILES_FILE"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_STATIC_PEERS=""
unset ROS_LOCALHOST_ONLY  # deprecated in Jazzy; conflicts with the discovery range
if [ -z "${ROS_DOMAIN_ID:-}" ]; then
    ROS_DOMAIN_ID=$(( $$ % 101 + 1 ))
fi
export ROS_DOMAIN_ID
