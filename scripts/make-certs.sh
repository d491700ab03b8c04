#!/usr/bin/env bash
# Certificates for a cell bus with TLS + mutual TLS: a CA, the router's certificate and one
# client certificate per node, made with openssl.
#
#   scripts/make-certs.sh DIR [NODE...]
#
# DIR gets ca.pem (what every node trusts), ca-key.pem (keep it offline after this),
# router.pem + router-key.pem, and <node>.pem + <node>-key.pem for each NODE (default:
# runtime recorder operator arm vicon gripper launcher viewer; add plant, ur-controller and
# vicon-server for a fake cell on TLS). A node's certificate CN is its node name:
# the router's access_control rules (plans/cell-tls.json5) grant rights by that CN.
# ROUTER_SANS (default "IP:127.0.0.1,DNS:localhost") lists the names and addresses the
# nodes use to reach the router; TLS checks the router's certificate against them, so add
# the router host's real address, e.g. ROUTER_SANS="IP:192.0.2.1,DNS:cell-hub".
# DAYS (default 825) is how long the leaf certificates are valid.
#
# Private keys are written 0600 and DIR gets a .gitignore of "*": never commit generated
# keys. An existing file is never overwritten: run it again on DIR to add a node signed by
# the same CA; use a new DIR to rotate everything.
set -euo pipefail

if [ $# -lt 1 ] || [ "$1" = "-h" ] || [ "$1" = "--help" ]; then
  sed -n '2,19p' "$0" | sed 's/^# \{0,1\}//' >&2
  exit 2
fi
command -v openssl >/dev/null 2>&1 || { echo "make-certs: openssl is not installed" >&2; exit 1; }

dir=$1
shift
nodes=("$@")
[ ${#nodes[@]} -gt 0 ] || nodes=(runtime recorder operator arm vicon gripper launcher viewer)
sans=${ROUTER_SANS:-IP:127.0.0.1,DNS:localhost}
days=${DAYS:-825}

for n in "${nodes[@]}"; do
  # The name becomes a file name and a certificate CN: keep it to what a node name may be.
  [[ $n =~ ^[a-z][a-z0-9_-]{0,31}$ ]] || { echo "make-certs: bad node name '$n'" >&2; exit 2; }
  [ "$n" != router ] || { echo "make-certs: 'router' is the router's own certificate, not a node" >&2; exit 2; }
  for f in "$dir/$n.pem" "$dir/$n-key.pem"; do
    [ ! -e "$f" ] || { echo "make-certs: $f exists (a new directory rotates everything)" >&2; exit 1; }
  done
done

mkdir -p "$dir"
[ -e "$dir/.gitignore" ] || printf '*\n' >"$dir/.gitignore"
umask 077
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }
serial() { echo "0x$(openssl rand -hex 16)"; }

if [ ! -e "$dir/ca.pem" ]; then
  key "$dir/ca-key.pem"
  openssl req -x509 -new -key "$dir/ca-key.pem" -sha256 -days 3650 -subj "/CN=cellrt cell CA $(openssl rand -hex 4)" \
    -set_serial "$(serial)" \
    -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out "$dir/ca.pem" 2>/dev/null
fi

# leaf NAME EXTENSIONS: a key and a certificate with CN=NAME signed by the CA.
leaf() {
  local name=$1 ext=$2
  key "$dir/$name-key.pem"
  openssl req -new -key "$dir/$name-key.pem" -subj "/CN=$name" -out "$tmp/$name.csr" 2>/dev/null
  printf '%b' "$ext" >"$tmp/$name.ext"
  openssl x509 -req -in "$tmp/$name.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca-key.pem" -set_serial "$(serial)" \
    -sha256 -days "$days" -extfile "$tmp/$name.ext" -out "$dir/$name.pem" 2>/dev/null
}

base='basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\n'
[ -e "$dir/router.pem" ] || leaf router "${base}extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=$sans\n"
for n in "${nodes[@]}"; do
  leaf "$n" "${base}extendedKeyUsage=clientAuth\nsubjectAltName=DNS:$n\n"
done
for f in "$dir"/*.pem; do
  case $f in *-key.pem) chmod 600 "$f" ;; *) chmod 644 "$f" ;; esac
done
echo "make-certs: CA, router and ${nodes[*]} certificates in $dir" >&2
