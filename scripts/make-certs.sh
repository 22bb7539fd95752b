#!/usr/bin/env bash
# Make the secrets of a secured InTAP deployment (docs/security.md): a certificate authority, one certificate per
# identity (common name = the identity, which the router's access control matches), and with --passwords a
# username/password dictionary for the router plus one password file per identity.
#
#   scripts/make-certs.sh [-o DIR] [-H HOST]... [-d DAYS] [--passwords] [-f] [IDENTITY...]
#
#   -o DIR        where to write (default ./secrets); DIR gets a .gitignore so its contents are never committed
#   -H HOST       a name or IP address clients use to reach the router (repeatable; localhost and 127.0.0.1
#                 are always included); goes into the router certificate's subjectAltName
#   -d DAYS       validity of new certificates (default 825)
#   --passwords   also write users.txt (the router's usrpwd dictionary) and IDENTITY.password for each identity
#   -f            replace existing certificates and passwords of the named identities (the CA is always kept)
#   IDENTITY...   default: router sim segmenter graph-store tool-estimator executor viewer gui operator
#                 ros-bridge (intap ros-bridge) ros (the ROS 2 nodes of the robot, on rmw_zenoh: docs/ros2.md)
#
# An existing DIR/ca.key is reused, so running again adds identities under the same CA. Needs openssl >= 1.1.1.
set -euo pipefail

out=./secrets
days=825
passwords=0
force=0
hosts=(localhost 127.0.0.1)
names=()
while [ $# -gt 0 ]; do
  case "$1" in
    -o) out="$2"; shift 2 ;;
    -H) hosts+=("$2"); shift 2 ;;
    -d) days="$2"; shift 2 ;;
    --passwords) passwords=1; shift ;;
    -f) force=1; shift ;;
    -h|--help) sed -n '2,17p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    -*) echo "make-certs.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
    *) names+=("$1"); shift ;;
  esac
done
[ ${#names[@]} -gt 0 ] || names=(router sim segmenter graph-store tool-estimator executor viewer gui operator ros-bridge ros)
command -v openssl >/dev/null || { echo "make-certs.sh: openssl not found" >&2; exit 1; }
case "$days" in ''|*[!0-9]*) echo "make-certs.sh: -d needs a number of days, got '$days'" >&2; exit 2 ;; esac
for n in "${names[@]}"; do
  case "$n" in
    *[!A-Za-z0-9._-]*|'') echo "make-certs.sh: bad identity '$n' (letters, digits, . _ - only)" >&2; exit 2 ;;
  esac
done

umask 077
mkdir -p "$out"
[ -f "$out/.gitignore" ] || printf '# secrets: never commit\n*\n' > "$out/.gitignore"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

newkey() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

if [ ! -f "$out/ca.key" ]; then
  newkey "$out/ca.key"
  openssl req -x509 -new -key "$out/ca.key" -sha256 -days 3650 -subj "/CN=InTAP cell CA" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out "$out/ca.crt" 2>/dev/null
  echo "make-certs.sh: new CA $out/ca.crt"
fi

san_of() {  # subjectAltName of an identity's certificate: its name, and for the router every -H host
  local n="$1" san="DNS:$1" h
  if [ "$n" = router ]; then
    for h in "${hosts[@]}"; do
      if [[ "$h" =~ ^[0-9.]+$ || "$h" == *:* ]]; then san+=",IP:$h"; else san+=",DNS:$h"; fi
    done
  fi
  echo "$san"
}

for n in "${names[@]}"; do
  if [ -f "$out/$n.crt" ] && [ "$force" = 0 ]; then
    echo "make-certs.sh: $out/$n.crt exists, kept (-f to replace)"
  else
    newkey "$out/$n.key"
    printf 'basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\n'`
           `'extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=%s\n' "$(san_of "$n")" > "$tmp/ext"
    openssl req -new -key "$out/$n.key" -subj "/CN=$n" -out "$tmp/$n.csr" 2>/dev/null
    openssl x509 -req -in "$tmp/$n.csr" -CA "$out/ca.crt" -CAkey "$out/ca.key" -CAcreateserial \
      -days "$days" -sha256 -extfile "$tmp/ext" -out "$out/$n.crt" 2>/dev/null
    echo "make-certs.sh: $out/$n.crt (CN=$n)"
  fi
  if [ "$passwords" = 1 ] && [ "$n" != router ] && { [ ! -f "$out/$n.password" ] || [ "$force" = 1 ]; }; then
    openssl rand -hex 24 > "$out/$n.password"
  fi
done

if [ "$passwords" = 1 ]; then  # the router's dictionary: every identity that has a password file
  : > "$tmp/users.txt"
  for f in "$out"/*.password; do
    n=$(basename "$f" .password)
    printf '%s:%s\n' "$n" "$(cat "$f")" >> "$tmp/users.txt"
  done
  mv "$tmp/users.txt" "$out/users.txt"
  echo "make-certs.sh: $out/users.txt (usrpwd dictionary of the router) and $out/<identity>.password"
fi
