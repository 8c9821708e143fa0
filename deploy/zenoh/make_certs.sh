#!/usr/bin/env bash
# A private CA and one TLS identity per bronchovo service, for Zenoh with mutual TLS.
#
#   deploy/zenoh/make_certs.sh [OUT_DIR] [NAME ...]
#
# OUT_DIR defaults to secrets/zenoh (gitignored). NAMEs default to the six services and cli
# (operator tools such as a health check).
# Each NAME gets NAME.pem (certificate, CN=NAME) and NAME-key.pem (PKCS#8 EC P-256 key),
# signed by OUT_DIR/ca.pem, valid for both ends of a link (serverAuth and clientAuth).
# The subjectAltName says where the service is reached: PERCEPTION_SAN for detector,
# depth and vo, CART_SAN for the others, e.g.
#   PERCEPTION_SAN="DNS:gpu-box.local,IP:10.0.0.2" CART_SAN="DNS:cart.local,IP:10.0.0.3"
# (both default to DNS:localhost,IP:127.0.0.1). An existing CA in OUT_DIR is reused, so a
# service added later joins the same trust; an existing identity is left alone.
# The CA key (ca-key.pem) signs identities and belongs on no host: keep it offline.
set -euo pipefail

out="${1:-secrets/zenoh}"
shift || true
names=("$@")
if [ ${#names[@]} -eq 0 ]; then
  names=(detector depth vo observer recorder source cli)
fi
days="${DAYS:-825}"
perception_san="${PERCEPTION_SAN:-DNS:localhost,IP:127.0.0.1}"
cart_san="${CART_SAN:-DNS:localhost,IP:127.0.0.1}"

command -v openssl >/dev/null || { echo "make_certs.sh: openssl not found" >&2; exit 1; }
mkdir -p "$out"
chmod 700 "$out"
umask 077
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
# openssl chatters on stderr when it succeeds: show what it says only when it fails.
quiet() { local said; said="$("$@" 2>&1)" || { echo "$said" >&2; return 1; }; }

if [ ! -f "$out/ca.pem" ]; then
  quiet openssl req -x509 -new -noenc -days "$days" -subj "/CN=bronchovo-ca" \
    -newkey ec -pkeyopt ec_paramgen_curve:P-256 -keyout "$out/ca-key.pem" -out "$out/ca.pem" \
    -addext "basicConstraints=critical,CA:TRUE" \
    -addext "keyUsage=critical,keyCertSign,cRLSign"
  chmod 644 "$out/ca.pem"
  echo "make_certs.sh: new CA $out/ca.pem"
fi

for name in "${names[@]}"; do
  case "$name" in
    *[!A-Za-z0-9_.-]*|"") echo "make_certs.sh: bad name '$name'" >&2; exit 1 ;;
  esac
  if [ -f "$out/$name.pem" ]; then
    echo "make_certs.sh: $out/$name.pem exists, kept"
    continue
  fi
  case "$name" in
    detector|depth|vo) san="$perception_san" ;;
    *) san="$cart_san" ;;
  esac
  printf '%s\n' \
    "basicConstraints=critical,CA:FALSE" \
    "keyUsage=critical,digitalSignature" \
    "extendedKeyUsage=serverAuth,clientAuth" \
    "subjectAltName=$san" >"$work/ext"
  quiet openssl req -new -noenc -subj "/CN=$name" -newkey ec -pkeyopt ec_paramgen_curve:P-256 \
    -keyout "$out/$name-key.pem" -out "$work/$name.csr"
  quiet openssl x509 -req -in "$work/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca-key.pem" \
    -CAcreateserial -days "$days" -extfile "$work/ext" -out "$out/$name.pem"
  chmod 644 "$out/$name.pem"
  echo "make_certs.sh: $out/$name.pem (CN=$name, $san)"
done
