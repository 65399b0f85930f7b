#!/usr/bin/env bash
# PX4 SITL (SIH, headless, no Gazebo) for tests/mavlink/sitl_px4.py, built once into build/px4 (a cache).
#
#   tests/mavlink/sitl/build_px4.sh            # make test-sitl runs it; does nothing if bin/px4 exists
#   EMASS_PX4_DIR=/elsewhere FORCE=1 tests/mavlink/sitl/build_px4.sh
#
# Source: $EMASS_PX4_DIR/src, a PX4-Autopilot tree with the submodules a SITL build needs
# (src/modules/mavlink/mavlink + its pymavlink, src/lib/events/libevents, src/lib/heatshrink/heatshrink,
# src/drivers/gps/devices, src/modules/uxrce_dds_client/Micro-XRCE-DDS-Client). Without one it clones
# https://github.com/PX4/PX4-Autopilot with --recursive (network needed). On the bench machine of
# 2026-12-16 the upstream snapshot was too large to bring (980 MB > 500 MB), so the tree was a fork of
# recent main (nguyentri/PX4-Autopilot 289f3203ec) with each submodule at the commit that tree pins.
#
# The build is the px4_sitl target with a board label "emass" (boards/px4/sitl/emass.px4board, written
# here) that leaves out what SIH does not need and what the tree could not supply (gyro_fft's CMSIS
# tables were missing from the snapshot; no uXRCE-DDS, Gazebo, rovers, boats, examples). About 10 min
# on 2 cores at nice 19; 300 MB.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/../../.." && pwd)"
DIR="${EMASS_PX4_DIR:-$ROOT/build/px4}"
SRC="$DIR/src"
BUILD="$DIR/build"
if [ -x "$BUILD/bin/px4" ] && [ -z "${FORCE:-}" ]; then
  echo "PX4 SITL: cached build $BUILD/bin/px4"
  exit 0
fi
if [ ! -f "$SRC/CMakeLists.txt" ]; then
  echo "PX4 SITL: cloning PX4-Autopilot into $SRC"
  git clone --recursive --depth 1 --shallow-submodules https://github.com/PX4/PX4-Autopilot "$SRC"
fi
cat > "$SRC/boards/px4/sitl/emass.px4board" <<'BOARD'
CONFIG_MODULES_GYRO_FFT=n
CONFIG_MODULES_UXRCE_DDS_CLIENT=n
CONFIG_MODULES_SIMULATION_GZ_MSGS=n
CONFIG_MODULES_SIMULATION_GZ_BRIDGE=n
CONFIG_MODULES_SIMULATION_GZ_PLUGINS=n
CONFIG_MODULES_ROVER_ACKERMANN=n
CONFIG_MODULES_ROVER_DIFFERENTIAL=n
CONFIG_MODULES_ROVER_MECANUM=n
CONFIG_MODULES_ROVER_POS_CONTROL=n
CONFIG_MODULES_UUV_ATT_CONTROL=n
CONFIG_MODULES_UUV_POS_CONTROL=n
CONFIG_MODULES_AIRSHIP_ATT_CONTROL=n
CONFIG_MODULES_GIMBAL=n
CONFIG_MODULES_PAYLOAD_DELIVERER=n
CONFIG_MODULES_CAMERA_FEEDBACK=n
CONFIG_DRIVERS_CAMERA_TRIGGER=n
CONFIG_DRIVERS_OSD_MSP_OSD=n
CONFIG_MODULES_LOCAL_POSITION_ESTIMATOR=n
CONFIG_MODULES_ATTITUDE_ESTIMATOR_Q=n
CONFIG_MODULES_FW_AUTOTUNE_ATTITUDE_CONTROL=n
CONFIG_MODULES_MC_AUTOTUNE_ATTITUDE_CONTROL=n
CONFIG_MODULES_TEMPERATURE_COMPENSATION=n
CONFIG_MODULES_LANDING_TARGET_ESTIMATOR=n
CONFIG_EXAMPLES_DYN_HELLO=n
CONFIG_EXAMPLES_FAKE_GPS=n
CONFIG_EXAMPLES_FAKE_IMU=n
CONFIG_SYSTEMCMDS_BSONDUMP=n
CONFIG_SYSTEMCMDS_SD_BENCH=n
CONFIG_EXAMPLES_FAKE_MAGNETOMETER=n
CONFIG_EXAMPLES_HELLO=n
CONFIG_EXAMPLES_PX4_MAVLINK_DEBUG=n
CONFIG_EXAMPLES_PX4_SIMPLE_APP=n
CONFIG_EXAMPLES_WORK_ITEM=n
BOARD
# PX4's code generators (empy < 4, genmsg, kconfiglib, ...) in a venv of their own
if [ ! -x "$DIR/venv/bin/python" ] || ! "$DIR/venv/bin/python" -c "import em, genmsg, kconfiglib" 2>/dev/null; then
  rm -rf "$DIR/venv"
  python3 -m venv "$DIR/venv"
  "$DIR/venv/bin/pip" install -q "empy>=3.3,<4" jinja2 pyyaml jsonschema kconfiglib pyros-genmsg packaging \
    future lxml toml psutil six setuptools wheel pymavlink pyserial numpy
fi
export PATH="$DIR/venv/bin:$PATH"
rm -rf "$BUILD"  # a fresh tree: a moved or half-built one confuses cmake's cache
mkdir -p "$BUILD"
cd "$BUILD"
nice -n 19 cmake -G Ninja -DCONFIG=px4_sitl_emass -DCMAKE_BUILD_TYPE=RelWithDebInfo \
  -DCMAKE_C_FLAGS=-g0 -DCMAKE_CXX_FLAGS=-g0 "$SRC" > cmake.log
nice -n 19 ninja -j "${JOBS:-2}"
echo "PX4 SITL: built $BUILD/bin/px4"
