# shellcheck shell=bash
# Shared by coolpi-4b/deploy.sh and turtlebot4/deploy.sh (sourced, not run). The caller sets
#   ROBOT_DIR     its folder (hardware/<platform>)
#   UNITS         systemd units in ROBOT_DIR to install and enable (the first one is gta-onboard)
#   EXTRA_FILES   "SRC:DEST" pairs, SRC relative to ROBOT_DIR, DEST absolute on the robot
# and calls deploy_main "$@".
#
# Usage: deploy.sh HOST [--dry-run] [--binary PATH] [--native]
#   HOST          ssh destination (user@robot), a sudoer
#   --dry-run     print every step (build, copies, remote commands) instead of doing it
#   --binary PATH copy this gta-onboard instead of building one
#   --native      build for this machine (run deploy.sh on the board itself, HOST=localhost)
# Environment: GTA_TARGET (default aarch64-unknown-linux-gnu), CARGO (default cargo).

set -euo pipefail

DRY_RUN=0
HOST=""
BINARY=""
NATIVE=0

run() {
  if [ "$DRY_RUN" -eq 1 ]; then
    printf '+ %s\n' "$*"
  else
    "$@"
  fi
}

usage() {
  printf 'usage: %s HOST [--dry-run] [--binary PATH] [--native]\n' "$0" >&2
  exit 2
}

deploy_main() {
  while [ $# -gt 0 ]; do
    case "$1" in
      --dry-run) DRY_RUN=1 ;;
      --native) NATIVE=1 ;;
      --binary)
        [ $# -ge 2 ] || usage
        BINARY="$2"
        shift
        ;;
      -h | --help) usage ;;
      -*) printf 'unknown option %s\n' "$1" >&2; usage ;;
      *)
        [ -z "$HOST" ] || usage
        HOST="$1"
        ;;
    esac
    shift
  done
  [ -n "$HOST" ] || usage

  local repo target cargo
  repo="$(cd "$ROBOT_DIR/../.." && pwd)"
  target="${GTA_TARGET:-aarch64-unknown-linux-gnu}"
  cargo="${CARGO:-cargo}"

  # 1. build
  if [ -z "$BINARY" ]; then
    if [ "$NATIVE" -eq 1 ]; then
      run "$cargo" build --release --locked -p gta-onboard --manifest-path "$repo/Cargo.toml"
      BINARY="$repo/target/release/gta-onboard"
    else
      run "$cargo" build --release --locked -p gta-onboard --target "$target" \
        --manifest-path "$repo/Cargo.toml"
      BINARY="$repo/target/$target/release/gta-onboard"
    fi
  fi
  if [ "$DRY_RUN" -eq 0 ] && [ ! -x "$BINARY" ]; then
    printf 'no executable gta-onboard at %s\n' "$BINARY" >&2
    exit 1
  fi

  # 2. copy to a staging folder on the robot
  local stage="/tmp/gta-deploy"
  run ssh "$HOST" "rm -rf $stage && mkdir -p $stage"
  run scp "$BINARY" "$HOST:$stage/gta-onboard"
  run scp "$ROBOT_DIR/gta-onboard.toml" "$HOST:$stage/gta-onboard.toml"
  local unit pair src
  for unit in $UNITS; do
    run scp "$ROBOT_DIR/$unit" "$HOST:$stage/$unit"
  done
  for pair in $EXTRA_FILES; do
    src="${pair%%:*}"
    run scp "$ROBOT_DIR/$src" "$HOST:$stage/$(basename "$src")"
  done

  # 3. install: user, folders, binary, config (an edited one on the robot is kept), units
  local script="set -e
id -u gta >/dev/null 2>&1 || sudo useradd --system --home-dir /var/lib/gta --shell /usr/sbin/nologin gta
sudo install -d -m 0755 /etc/gta
sudo install -d -o gta -g gta -m 0750 /var/lib/gta /var/lib/gta/recordings
sudo install -m 0755 $stage/gta-onboard /usr/local/bin/gta-onboard
if [ -e /etc/gta/gta-onboard.toml ]; then sudo install -m 0644 $stage/gta-onboard.toml /etc/gta/gta-onboard.toml.new; echo 'kept /etc/gta/gta-onboard.toml; the new one is /etc/gta/gta-onboard.toml.new'; else sudo install -m 0644 $stage/gta-onboard.toml /etc/gta/gta-onboard.toml; fi
[ -e /etc/gta/gta-onboard.env ] || { sudo install -m 0600 /dev/null /etc/gta/gta-onboard.env; echo 'put GTA_ROBOT_TOKEN=... in /etc/gta/gta-onboard.env (mode 0600)'; }"
  for unit in $UNITS; do
    script="$script
sudo install -m 0644 $stage/$unit /etc/systemd/system/$unit"
  done
  local dest
  for pair in $EXTRA_FILES; do
    src="${pair%%:*}"
    dest="${pair#*:}"
    script="$script
sudo install -D -m 0644 $stage/$(basename "$src") $dest"
  done
  script="$script
sudo udevadm control --reload-rules && sudo udevadm trigger
sudo sysctl --system >/dev/null
sudo systemctl daemon-reload
sudo -u gta /usr/local/bin/gta-onboard check --offline --config /etc/gta/gta-onboard.toml
sudo systemctl enable $UNITS
rm -rf $stage"
  run ssh "$HOST" "$script"

  printf 'deployed to %s: start with  ssh %s sudo systemctl start %s\n' \
    "$HOST" "$HOST" "${UNITS%% *}"
}
