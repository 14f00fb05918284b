#!/bin/sh
# System packages the test suite needs beyond pip: Debian's Chromium (the dashboard's
# browser tests), iproute2 (network namespaces for the CAN and multi-host tests) and
# openssl (test certificates); then Foxglove's MCAP reader from npm (the independent
# check that recordings are standard). Installs only what is missing; sudo when not root.
set -eu
here=$(dirname "$0")
missing=""
command -v chromium >/dev/null 2>&1 || missing="$missing chromium"
command -v ip >/dev/null 2>&1 || missing="$missing iproute2"
command -v openssl >/dev/null 2>&1 || missing="$missing openssl"
command -v npm >/dev/null 2>&1 || missing="$missing npm"
if [ -n "$missing" ]; then
  if [ "$(id -u)" = 0 ]; then sudo=""; else sudo="sudo"; fi
  echo "installing:$missing"
  $sudo apt-get update -q
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -q $missing
fi
npm ci --prefix "$here/mcap_check" --no-audit --no-fund --loglevel=error
