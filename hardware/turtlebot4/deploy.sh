#!/usr/bin/env bash
# Builds gta-onboard for the TurtleBot 4's Raspberry Pi 4 (aarch64), copies it with the config,
# the systemd units, the udev rules, the sysctl settings and the Cyclone DDS profile to HOST over
# ssh, installs them and enables the service (it does not start it). See hardware/README.md.
#   hardware/turtlebot4/deploy.sh ubuntu@rover1.local [--dry-run] [--binary PATH] [--native]
set -euo pipefail
ROBOT_DIR="$(cd "$(dirname "$0")" && pwd)"
UNITS="gta-onboard.service realsense-camera.service"
EXTRA_FILES="99-gta.rules:/etc/udev/rules.d/99-gta.rules 90-gta.conf:/etc/sysctl.d/90-gta.conf cyclonedds.xml:/etc/gta/cyclonedds.xml"
export ROBOT_DIR UNITS EXTRA_FILES
# shellcheck source=SCRIPTDIR/../deploy-lib.sh
source "$ROBOT_DIR/../deploy-lib.sh"
deploy_main "$@"
