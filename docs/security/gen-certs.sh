#!/usr/bin/env bash
# Makes a lab CA, a certificate for the robot PC and one for a workstation, for the secure bus
# setup (docs/BUS.md). Run once per lab for the CA and the robot; then, with the CA in OUT_DIR,
# again with a new CLIENT_NAME for each further workstation (it keeps the existing CA).
# Usage: gen-certs.sh OUT_DIR ROBOT_HOSTNAME [ROBOT_IP] [CLIENT_NAME]
set -euo pipefail
out=${1:?out dir}; host=${2:?robot hostname}; ip=${3:-127.0.0.1}; client=${4:-client}
mkdir -p "$out"; cd "$out"
if [ ! -e ca.pem ]; then
    openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days 3650 \
        -keyout ca.key -out ca.pem -subj "/CN=fiveshot lab CA"
fi
if [ ! -e robot.pem ]; then
    openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
        -keyout robot.key -out robot.csr -subj "/CN=$host"
    openssl x509 -req -in robot.csr -CA ca.pem -CAkey ca.key -CAcreateserial -days 825 \
        -extfile <(printf "subjectAltName=DNS:%s,IP:%s" "$host" "$ip") -out robot.pem
fi
# A workstation's client certificate (mutual TLS: the robot accepts only the lab CA's).
openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
    -keyout "$client.key" -out "$client.csr" -subj "/CN=$client"
openssl x509 -req -in "$client.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -days 825 \
    -extfile <(printf "extendedKeyUsage=clientAuth") -out "$client.pem"
chmod 600 ca.key robot.key "$client.key"
echo "wrote $out/ca.pem robot.pem robot.key $client.pem $client.key (keep ca.key offline)"
