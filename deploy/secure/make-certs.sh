#!/usr/bin/env bash
# make-certs.sh: a test certificate authority and one certificate per afcbench role.
#
#   deploy/secure/make-certs.sh [--days N] [--router-host HOST]... [--force] OUTDIR
#
# Writes into OUTDIR (created, mode 0700):
#   ca.pem                   the CA certificate: every host needs it (root_ca_certificate)
#   ca.key                   the CA private key: keep it off the bench hosts once done
#   <role>.pem, <role>.key   one certificate + private key per role, CN = the role, for
#                            router emulator controller dashboard recorder observer
#
# The router's certificate names the hosts clients reach it by (subjectAltName): always
# localhost and 127.0.0.1, plus each --router-host (an IPv4/IPv6 address or a DNS name).
# Clients check that name (verify_name_on_connect), so give every address or name that
# appears in a client's `tls/HOST:PORT` endpoint.
#
# This is a *test* CA: fine for a lab, but a site with its own PKI should issue the same
# certificates (CN = role, clientAuth; the router's with serverAuth and its names) there.
# Private keys are generated here and never belong in the repository.
set -euo pipefail

ROLES=(router emulator controller dashboard recorder observer)
days=825
force=0
router_hosts=()
outdir=""

usage() { sed -n '2,20p' "$0" | sed 's/^# \{0,1\}//'; }
die() { echo "make-certs.sh: error: $*" >&2; exit 2; }

while [[ $# -gt 0 ]]; do
  case "$1" in
    --days) [[ $# -ge 2 ]] || die "--days needs a value"; days="$2"; shift 2 ;;
    --router-host) [[ $# -ge 2 ]] || die "--router-host needs a value"; router_hosts+=("$2"); shift 2 ;;
    --force) force=1; shift ;;
    -h|--help) usage; exit 0 ;;
    -*) die "unknown option $1 (see --help)" ;;
    *) [[ -z "$outdir" ]] || die "one OUTDIR only (got $outdir and $1)"; outdir="$1"; shift ;;
  esac
done
[[ -n "$outdir" ]] || { usage >&2; die "name the directory to write the certificates into"; }
[[ "$days" =~ ^[0-9]+$ && "$days" -gt 0 ]] || die "--days must be a positive integer, got $days"
command -v openssl >/dev/null || die "openssl is not installed"
if [[ -e "$outdir/ca.pem" && $force -eq 0 ]]; then
  die "$outdir/ca.pem exists: use --force to replace the whole set"
fi

umask 077
mkdir -p "$outdir"
chmod 700 "$outdir"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

san="DNS:localhost,IP:127.0.0.1"
for host in "${router_hosts[@]}"; do
  if [[ "$host" =~ ^[0-9.]+$ || "$host" == *:* ]]; then san+=",IP:$host"; else san+=",DNS:$host"; fi
done

new_key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

new_key "$outdir/ca.key"
openssl req -x509 -new -key "$outdir/ca.key" -sha256 -days "$days" -subj "/O=afcbench test CA/CN=afcbench-ca" \
  -addext "basicConstraints=critical,CA:TRUE,pathlen:0" -addext "keyUsage=critical,keyCertSign,cRLSign" \
  -out "$outdir/ca.pem"

for role in "${ROLES[@]}"; do
  if [[ "$role" == router ]]; then
    names="$san"; usage_ext="serverAuth,clientAuth"
  else
    names="DNS:$role"; usage_ext="clientAuth"
  fi
  cat > "$work/$role.ext" <<EXT
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature,keyEncipherment
extendedKeyUsage=$usage_ext
subjectAltName=$names
EXT
  new_key "$outdir/$role.key"
  openssl req -new -key "$outdir/$role.key" -subj "/O=afcbench/CN=$role" -out "$work/$role.csr"
  openssl x509 -req -in "$work/$role.csr" -CA "$outdir/ca.pem" -CAkey "$outdir/ca.key" -CAcreateserial \
    -CAserial "$work/ca.srl" -days "$days" -sha256 -extfile "$work/$role.ext" -out "$outdir/$role.pem" 2>/dev/null
done
chmod 644 "$outdir"/*.pem
echo "make-certs.sh: CA and certificates for ${ROLES[*]} in $outdir (router names: $san)"
