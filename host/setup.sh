#!/usr/bin/env bash
# What the host needs before the venv and the images: Debian packages and a running Docker Engine.
# Idempotent and quick when everything is there; `make venv` (so every entry point) calls it.
#   debootstrap            base image when the engine has no image and there is no registry
#   libnetfilter-queue-dev builds NetfilterQueue (the shaper's nfqueue backend)
#   iptables nftables iproute2  the shaper and the conduits
#   gcc make               the wheelhouse and the entry points
#   chromium chromium-driver  the live view's browser tests (headless, through selenium)
#   tshark                 reads the captures' pcapng in the tests, as Wireshark would
set -euo pipefail
packages=(debootstrap libnetfilter-queue-dev iptables nftables iproute2 make gcc
          chromium chromium-driver tshark)

missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
  if [[ $(id -u) != 0 ]]; then
    echo "host/setup.sh: missing Debian packages: ${missing[*]}; run as root or:" >&2
    echo "  sudo apt-get install --no-install-recommends ${missing[*]}" >&2
    exit 1
  fi
  echo "host/setup.sh: installing ${missing[*]}"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

# A daemon started from here must not keep our open files: a lock its caller holds (as in
# `flock LOCK make test`) would be held by dockerd for as long as it runs.
without_our_fds() {
  local fd
  for fd in /proc/$BASHPID/fd/*; do
    fd=${fd##*/}
    ((fd > 2)) && eval "exec $fd>&-"
  done
  "$@"
}

if ! docker info >/dev/null 2>&1; then
  echo "host/setup.sh: the Docker Engine is not running; starting it"
  (without_our_fds service docker start >/dev/null 2>&1) || true
  for _ in $(seq 20); do docker info >/dev/null 2>&1 && break; sleep 1; done
  if ! docker info >/dev/null 2>&1; then
    (without_our_fds setsid dockerd >/var/log/dockerd.log 2>&1 </dev/null &)
    for _ in $(seq 60); do docker info >/dev/null 2>&1 && break; sleep 1; done
  fi
  docker info >/dev/null 2>&1 || { echo "host/setup.sh: could not start dockerd" \
    "(see /var/log/dockerd.log)" >&2; exit 1; }
fi
