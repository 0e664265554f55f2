#!/usr/bin/env bash
# Makes a lab CA and a certificate for the robot PC, for the secure bus setup (docs/BUS.md).
# Usage: gen-certs.sh OUT_DIR ROBOT_HOSTNAME [ROBOT_IP]
set -euo pipefail
out=${1:?out dir}; host=${2:?robot hostname}; ip=${3:-127.0.0.1}
mkdir -p "$out"; cd "$out"
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days 3650 \
    -keyout ca.key -out ca.pem -subj "/CN=fiveshot lab CA"
openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
    -keyout robot.key -out robot.csr -subj "/CN=$host"
openssl x509 -req -in robot.csr -CA ca.pem -CAkey ca.key -CAcreateserial -days 825 \
    -extfile <(printf "subjectAltName=DNS:%s,IP:%s" "$host" "$ip") -out robot.pem
chmod 600 ca.key robot.key
echo "wrote $out/ca.pem robot.pem robot.key (keep ca.key offline)"
