#!/bin/sh
# A private CA and one certificate per identity of a tether network, for zenoh's mutual TLS
# (config/zenoh/*.json5; docs/security.md):
#   relsvc-vehicle      the daemon on the companion computer (it listens)
#   relsvc-operator     the operator's station: the only one whose commands are obeyed
#   relsvc-recognition  the recognition module: the only one whose poses are used
# The common name is the identity zenoh's access control matches (cert_common_names).
#
# usage: make_certs.sh DIR [VEHICLE_ADDRESS ...]
#   DIR: where to write ca.pem and NAME.pem / NAME.key (created; an existing CA is reused, so
#        more certificates can be made later with the same one). Keep ca.key off the vehicle.
#   VEHICLE_ADDRESS: IP addresses or host names the others connect to the vehicle by (put in
#        the vehicle's certificate: zenoh checks the name it connects to); 127.0.0.1 and
#        localhost are always there. BlueOS's companion computer is 192.168.2.2.
# Needs openssl (1.1.1 or later). Certificates are valid for DAYS (default 825) days.
set -eu
if [ $# -lt 1 ]; then
    echo "usage: $0 DIR [VEHICLE_ADDRESS ...]" >&2
    exit 2
fi
dir=$1
shift
days=${DAYS:-825}
command -v openssl >/dev/null || { echo "$0: openssl not found" >&2; exit 1; }
mkdir -p "$dir"
umask 077

if [ ! -f "$dir/ca.key" ]; then
    openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days "$days" \
        -subj "/CN=relsvc tether CA" -keyout "$dir/ca.key" -out "$dir/ca.pem" \
        -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
        2>/dev/null
fi

san="DNS:localhost,IP:127.0.0.1"
for a in "$@"; do
    case $a in
        *[!0-9.]*) san="$san,DNS:$a" ;;
        *) san="$san,IP:$a" ;;
    esac
done

cert() {    # cert NAME SUBJECT_ALT_NAMES
    ext=$(mktemp)
    printf 'basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=%s\n' "$2" >"$ext"
    openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj "/CN=$1" \
        -keyout "$dir/$1.key.tmp" -out "$dir/$1.csr" 2>/dev/null
    # zenoh (rustls) reads PKCS#8 keys
    openssl pkcs8 -topk8 -nocrypt -in "$dir/$1.key.tmp" -out "$dir/$1.key"
    openssl x509 -req -in "$dir/$1.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" -CAcreateserial \
        -days "$days" -extfile "$ext" -out "$dir/$1.pem" 2>/dev/null
    rm -f "$ext" "$dir/$1.csr" "$dir/$1.key.tmp"
}

cert relsvc-vehicle "$san"
cert relsvc-operator "DNS:relsvc-operator"
cert relsvc-recognition "DNS:relsvc-recognition"
chmod 644 "$dir/ca.pem" "$dir"/relsvc-*.pem
echo "$dir: ca.pem, relsvc-vehicle, relsvc-operator, relsvc-recognition (.pem, .key)"
