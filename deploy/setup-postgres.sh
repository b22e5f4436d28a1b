#!/usr/bin/env bash
# Installs (if needed) and starts a throw-away PostgreSQL server on 127.0.0.1:54329 for the tests.
# Writes its URL to deploy/.postgres-url; tests read TESSERA_TEST_POSTGRES_URL or that file.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
port="${TESSERA_PG_PORT:-54329}"
data="${TESSERA_PG_DATA:-/tmp/tessera-pg-$port}"
find_bin() {
  for d in /usr/lib/postgresql/*/bin /usr/local/bin /usr/bin; do
    [ -x "$d/$1" ] && { echo "$d/$1"; return 0; }
  done
  return 1
}
if ! find_bin initdb >/dev/null; then
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq >/dev/null
  apt-get install -y -qq postgresql >/dev/null
fi
initdb="$(find_bin initdb)"; pg_ctl="$(find_bin pg_ctl)"
run_as() { if [ "$(id -u)" = "0" ]; then su postgres -s /bin/bash -c "$*"; else bash -c "$*"; fi; }
if [ ! -f "$data/PG_VERSION" ]; then
  mkdir -p "$data"; [ "$(id -u)" = "0" ] && chown postgres "$data"
  run_as "$initdb -D $data -U postgres --auth=trust >/dev/null"
fi
if ! run_as "$pg_ctl -D $data status" >/dev/null 2>&1; then
  run_as "$pg_ctl -D $data -o '-p $port -k /tmp -c listen_addresses=127.0.0.1' -l $data/log -w start >/dev/null"
fi
echo "postgresql+psycopg2://postgres@127.0.0.1:$port/postgres" > "$here/.postgres-url"
