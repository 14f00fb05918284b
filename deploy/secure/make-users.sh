#!/usr/bin/env bash
# make-users.sh: user/password credentials for the usrpwd profile (deploy/secure/usrpwd/).
#
#   deploy/secure/make-users.sh [--force] OUTDIR
#
# Writes into OUTDIR (mode 0700):
#   users.txt              the router's dictionary_file: one `role:password` per line
#   usrpwd/<role>.json5    a client configuration per role with its password filled in,
#                          from deploy/secure/usrpwd/<role>.json5
# for emulator controller dashboard recorder observer. Passwords are 32 random hex digits.
# Every file holds a secret: copy each role's file only to the host that runs the role.
set -euo pipefail

ROLES=(emulator controller dashboard recorder observer)
here="$(cd "$(dirname "$0")" && pwd)"
force=0
outdir=""
die() { echo "make-users.sh: error: $*" >&2; exit 2; }
while [[ $# -gt 0 ]]; do
  case "$1" in
    --force) force=1; shift ;;
    -h|--help) sed -n '2,13p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    -*) die "unknown option $1 (see --help)" ;;
    *) [[ -z "$outdir" ]] || die "one OUTDIR only (got $outdir and $1)"; outdir="$1"; shift ;;
  esac
done
[[ -n "$outdir" ]] || die "name the directory to write the credentials into"
[[ ! -e "$outdir/users.txt" || $force -eq 1 ]] || die "$outdir/users.txt exists: use --force to replace every password"
command -v openssl >/dev/null || die "openssl is not installed"

umask 077
mkdir -p "$outdir/usrpwd"
chmod 700 "$outdir" "$outdir/usrpwd"
: > "$outdir/users.txt"
for role in "${ROLES[@]}"; do
  template="$here/usrpwd/$role.json5"
  [[ -f "$template" ]] || die "missing template $template"
  password="$(openssl rand -hex 16)"
  printf '%s:%s\n' "$role" "$password" >> "$outdir/users.txt"
  sed "s/@password@/$password/" "$template" > "$outdir/usrpwd/$role.json5"
done
echo "make-users.sh: users.txt and usrpwd/{$(IFS=,; echo "${ROLES[*]}")}.json5 in $outdir"
