# Sourced by the demo and test scripts: keeps ROS 2 traffic on this machine, gives the run its own
# domain id and a writable log folder, and puts the venv prefix on the ament index.
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${STEREONET_VENV:-$repo/.venv}"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST   # Jazzy's default multicasts on every interface
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(( 1 + $$ % 101 ))}"  # 1-101: ROS's safe range on Linux
export ROS_LOG_DIR="${ROS_LOG_DIR:-$(mktemp -d -t stereonet_ros_log.XXXXXX)}"
export RMW_IMPLEMENTATION="${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}"
export AMENT_PREFIX_PATH="$venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
export PATH="$venv/bin:$PATH"
