#!/usr/bin/env bash
# Installs (if needed) and starts a one-node SLURM cluster on this machine for the tests: munged
# with Debian's packaged key, then slurmctld and slurmd with a slurm.conf of their own (state,
# spool, logs and pid files under $TESSERA_SLURM_DIR, ports 16817/16818, no cgroups). Idempotent:
# a daemon whose pid file names a live process is left running. Needs root (the daemons run as
# root here). Writes the slurm.conf path to deploy/.slurm-conf; tests read TESSERA_TEST_SLURM_CONF
# or that file and set SLURM_CONF. Stop it with deploy/stop-slurm.sh.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
dir="${TESSERA_SLURM_DIR:-/tmp/tessera-slurm}"
ctld_port="${TESSERA_SLURMCTLD_PORT:-16817}"
slurmd_port="${TESSERA_SLURMD_PORT:-16818}"
if [ "$(id -u)" != "0" ]; then
  echo "setup-slurm.sh: needs root (slurmd runs jobs as their users); skipped" >&2
  exit 0
fi
if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq >/dev/null
  apt-get install -y -qq slurm-wlm munge >/dev/null
fi
alive() { [ -f "$1" ] && kill -0 "$(cat "$1")" 2>/dev/null; }

# munge: the packaged key (/etc/munge/munge.key), its socket and pid file in /run/munge
mkdir -p /run/munge /var/lib/munge /var/log/munge
chown munge:munge /run/munge /var/lib/munge /var/log/munge
chmod 0755 /run/munge
if ! alive /run/munge/munged.pid; then
  runuser -u munge -- /usr/sbin/munged
fi
for _ in $(seq 50); do munge -n >/dev/null 2>&1 && break; sleep 0.1; done
munge -n | unmunge >/dev/null

# slurm: one node (this host) in one partition
host="$(hostname -s)"
cpus="$(nproc)"
mem_mb=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 * 8 / 10 ))
mkdir -p "$dir/state" "$dir/spool" "$dir/log"
conf="$dir/slurm.conf"
cat > "$conf.new" <<EOF
ClusterName=tessera-test
SlurmctldHost=$host(127.0.0.1)
SlurmctldPort=$ctld_port
SlurmdPort=$slurmd_port
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
ReturnToService=2
SchedulerType=sched/backfill
SlurmctldTimeout=30
SlurmdTimeout=30
InactiveLimit=0
KillWait=5
MinJobAge=60
NodeName=$host NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem_mb State=UNKNOWN
PartitionName=debug Nodes=$host Default=YES MaxTime=INFINITE State=UP OverSubscribe=FORCE:4
EOF
restart=0
if ! cmp -s "$conf.new" "$conf"; then mv "$conf.new" "$conf"; restart=1; else rm -f "$conf.new"; fi
export SLURM_CONF="$conf"
if [ "$restart" = 1 ]; then
  for d in slurmd slurmctld; do
    if alive "$dir/$d.pid"; then kill "$(cat "$dir/$d.pid")"; sleep 1; fi
  done
fi
alive "$dir/slurmctld.pid" || /usr/sbin/slurmctld -f "$conf"
alive "$dir/slurmd.pid" || /usr/sbin/slurmd -f "$conf"
ok=0
for _ in $(seq 100); do
  state="$(sinfo -h -n "$host" -o %T 2>/dev/null || true)"
  case "$state" in
    idle*|mix*|alloc*) ok=1; break ;;
    down*|drain*) scontrol update NodeName="$host" State=RESUME >/dev/null 2>&1 || true ;;
  esac
  sleep 0.2
done
if [ "$ok" != 1 ]; then
  echo "setup-slurm.sh: node $host is not up (state: ${state:-none}); see $dir/log/" >&2
  exit 1
fi
echo "$conf" > "$here/.slurm-conf"
