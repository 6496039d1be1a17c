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
#   RMW_*, FASTDDS_*, ROS_AUTOMATIC_DISCOVERY_RANGE, ROS_STATIC_PEERS, ROS_DOMAIN_ID
#                                the loopback-only DDS set, from egoallo_ros/nodes/dds_env.py
#                                (the domain per run, from the shell's pid, unless already set)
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

# The DDS variables come from egoallo_ros/nodes/dds_env.py, their one declaration (run by path:
# nothing needs to be installed yet). A ROS_DOMAIN_ID already set is kept.
if _egoallo_dds="$("$VIRTUAL_ENV/bin/python" "$EGOALLO_ROOT/egoallo_ros/nodes/dds_env.py" --pid $$)"; then
    eval "$_egoallo_dds"
    unset _egoallo_dds
else
    echo "tools/ros_env.sh: the loopback-only DDS environment is NOT set" >&2
    return 1
fi
