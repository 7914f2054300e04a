#!/usr/bin/env bash
# Makes a private CA and a server certificate signed by it, for a learner or
# `sweep serve` beyond loopback, plus a random shared token.
#
#   deploy/local/make-certs.sh DIR [NAME_OR_IP ...]
#
# DIR gets ca.pem (give it to actors and clients as --tls-ca), server.pem and
# server.key (--tls-cert, --tls-key) and token (--token-file). The names are
# the server's DNS names or IP addresses that clients will dial; localhost
# and 127.0.0.1 are always included. The server certificate is an end-entity
# certificate: rustls refuses a self-signed CA certificate used as a server's.
set -euo pipefail
if [ $# -lt 1 ]; then
    echo "usage: $0 DIR [NAME_OR_IP ...]" >&2
    exit 64
fi
dir=$1
shift
command -v openssl >/dev/null || { echo "$0: openssl is not installed" >&2; exit 69; }
mkdir -p "$dir"
umask 077
san="DNS:localhost,IP:127.0.0.1"
for name in "$@"; do
    if [[ $name =~ ^[0-9.]+$ || $name == *:* ]]; then
        san="$san,IP:$name"
    else
        san="$san,DNS:$name"
    fi
done
openssl req -x509 -newkey rsa:2048 -nodes -days 3650 -subj "/CN=sweep CA" \
    -keyout "$dir/ca.key" -out "$dir/ca.pem" 2>/dev/null
openssl req -newkey rsa:2048 -nodes -subj "/CN=sweep learner" \
    -keyout "$dir/server.key" -out "$dir/server.csr" 2>/dev/null
ext=$(mktemp)
trap 'rm -f "$ext"' EXIT
printf 'basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\nsubjectAltName=%s\n' "$san" >"$ext"
openssl x509 -req -in "$dir/server.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" \
    -CAcreateserial -days 825 -extfile "$ext" -out "$dir/server.pem" 2>/dev/null
rm -f "$dir/server.csr" "$dir/ca.srl"
if [ ! -s "$dir/token" ]; then
    openssl rand -hex 32 >"$dir/token"
fi
chmod 644 "$dir/ca.pem" "$dir/server.pem"
echo "wrote $dir/ca.pem, $dir/server.pem, $dir/server.key, $dir/token (names: $san)" >&2
