#!/usr/bin/env bash
# Passwords and per-service Zenoh configs from the template deploy/zenoh/service.json5.
#
#   deploy/zenoh/make_configs.sh [OUT_DIR] [NAME ...]
#
# OUT_DIR defaults to secrets/zenoh (gitignored). NAMEs default to the six services and cli.
# For each NAME: a random password, added to OUT_DIR/usrpwd.txt (the user:password dictionary
# every service checks its peers against) unless NAME is there already, and OUT_DIR/NAME.json5,
# the template with NAME and its password filled in. Pass it as --config (BRONCHOVO_ZENOH_CONFIG).
# SECRETS_PATH is the folder as the service sees it, written into the configs' file paths
# (default secrets/zenoh, relative to the service's working directory; e.g. /run/secrets/zenoh).
# Every file written here is a secret: keep them out of git and readable only by the services.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
template="$here/service.json5"
out="${1:-secrets/zenoh}"
shift || true
names=("$@")
if [ ${#names[@]} -eq 0 ]; then
  names=(detector depth vo observer recorder source cli)
fi
secrets_path="${SECRETS_PATH:-secrets/zenoh}"
case "$secrets_path" in
  *[!A-Za-z0-9_./-]*) echo "make_configs.sh: SECRETS_PATH may hold only [A-Za-z0-9_./-]" >&2; exit 1 ;;
esac

command -v openssl >/dev/null || { echo "make_configs.sh: openssl not found" >&2; exit 1; }
mkdir -p "$out"
chmod 700 "$out"
umask 077
dictionary="$out/usrpwd.txt"
touch "$dictionary"

for name in "${names[@]}"; do
  case "$name" in
    *[!A-Za-z0-9_.-]*|"") echo "make_configs.sh: bad name '$name'" >&2; exit 1 ;;
  esac
  password="$(awk -F: -v n="$name" '$1 == n { print substr($0, length(n) + 2); exit }' "$dictionary")"
  if [ -z "$password" ]; then
    password="$(openssl rand -hex 24)"
    printf '%s:%s\n' "$name" "$password" >>"$dictionary"
  fi
  sed -e "s|\"secrets/zenoh/|\"$secrets_path/|g" -e "s|@SERVICE@|$name|g" -e "s|@PASSWORD@|$password|g" \
    "$template" >"$out/$name.json5"
  echo "make_configs.sh: $out/$name.json5"
done
