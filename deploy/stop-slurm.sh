#!/usr/bin/env bash
# Stops the test SLURM daemons of deploy/setup-slurm.sh by their pid files (and munged by its own).
set -uo pipefail
dir="${TESSERA_SLURM_DIR:-/tmp/tessera-slurm}"
for pidfile in "$dir/slurmd.pid" "$dir/slurmctld.pid" /run/munge/munged.pid; do
  if [ -f "$pidfile" ] && kill -0 "$(cat "$pidfile")" 2>/dev/null; then
    kill "$(cat "$pidfile")"
  fi
done
