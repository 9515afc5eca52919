#!/usr/bin/env bash
# Start a throwaway PostgreSQL server on loopback for the PostgreSQL tests.
# Usage: source .ci/postgres.sh  (exports MPREG_TEST_POSTGRES_URL; call pg_stop to stop it)
# (sourced: the caller sets its own shell options)
if ! ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; then
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq postgresql >/dev/null
fi
PGBIN=$(ls -d /usr/lib/postgresql/*/bin | sort -V | tail -n 1)
PGPORT=${MPREG_PG_PORT:-55432}
PGTMP=$(mktemp -d /tmp/mpreg-pg.XXXXXX)
chown postgres "$PGTMP"
as_pg() { runuser -u postgres -- "$@"; }
as_pg "$PGBIN/initdb" -D "$PGTMP/data" -A trust -U postgres >/dev/null
as_pg "$PGBIN/pg_ctl" -D "$PGTMP/data" -l "$PGTMP/server.log" -w \
  -o "-c listen_addresses=127.0.0.1 -p $PGPORT -k $PGTMP -c fsync=on" start >/dev/null
as_pg "$PGBIN/createdb" -h 127.0.0.1 -p "$PGPORT" mpreg_test
export MPREG_TEST_POSTGRES_URL="postgresql+psycopg://postgres@127.0.0.1:$PGPORT/mpreg_test"
pg_stop() {
  as_pg "$PGBIN/pg_ctl" -D "$PGTMP/data" -m fast -w stop >/dev/null || true
  rm -rf "$PGTMP"
}
echo "PostgreSQL test server on 127.0.0.1:$PGPORT" >&2
