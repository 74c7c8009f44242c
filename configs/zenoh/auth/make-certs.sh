#!/usr/bin/env bash
# Make a CA, the service's certificate and one client certificate per name, for
# service-tls.json5 / client-tls.json5 (docs/remote.md):
#   configs/zenoh/auth/make-certs.sh OUT_DIR SERVICE_HOST [CLIENT_CN ...]
# SERVICE_HOST: the name or IP clients connect to (goes into the certificate's subjectAltName).
# CLIENT_CN: the common names the access control matches (default: operator viewer).
# EC P-256 keys, valid 365 days. Keep OUT_DIR/ca.key away from the controller once done.
set -euo pipefail
out=${1:?usage: make-certs.sh OUT_DIR SERVICE_HOST [CLIENT_CN ...]}
host=${2:?usage: make-certs.sh OUT_DIR SERVICE_HOST [CLIENT_CN ...]}
shift 2
clients=("$@")
[ ${#clients[@]} -gt 0 ] || clients=(operator viewer)
mkdir -p "$out"
cd "$out"
umask 077
if [[ $host =~ ^[0-9.]+$ || $host == *:* ]]; then san="IP:$host"; else san="DNS:$host"; fi
if [ ! -f ca.pem ]; then
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days 365 \
    -subj "/CN=ilqarm-ca" -keyout ca.key -out ca.pem 2>/dev/null
fi
sign() {  # name common-name subjectAltName
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -subj "/CN=$2" \
    -keyout "$1.key" -out "$1.csr" 2>/dev/null
  printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\n' \
    "$3" > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -days 365 \
    -extfile "$1.ext" -out "$1.pem" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}
sign service ilqarm-service "$san"
for cn in "${clients[@]}"; do sign "$cn" "$cn" "DNS:$cn"; done
chmod 644 ca.pem ./*.pem
echo "certificates in $out: ca.pem, service.pem/.key, ${clients[*]/%/.pem/.key}"
