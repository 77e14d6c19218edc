#!/usr/bin/env bash
# A one-node SLURM on this machine, to try `sweep.py --launcher slurm` against a real scheduler (as root; Debian's
# packages: apt-get install slurm-wlm munge). Its state and logs go under $SLURM_LOCAL (default /tmp/slurm-local).
#   sudo bash tools/slurm_local.sh start     # then: export SLURM_CONF=/tmp/slurm-local/slurm.conf; sinfo
#   sudo bash tools/slurm_local.sh stop
# (cred_expire=10: a requeued job waits 11 s before it may start again, not SLURM's default 121 s)
set -euo pipefail
dir=${SLURM_LOCAL:-/tmp/slurm-local}
host=$(hostname -s)
case "${1:-}" in
start)
    mkdir -p "$dir/state" "$dir/spool" /run/munge /var/log/munge /var/lib/munge
    chown -R munge:munge /run/munge /var/log/munge /var/lib/munge /etc/munge
    cat > "$dir/slurm.conf" <<CONF
ClusterName=local
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=cred_expire=10
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/slurmctld.log
SlurmdLogFile=$dir/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
MpiDefault=none
JobAcctGatherType=jobacct_gather/none
JobRequeue=1
NodeName=$host CPUs=$(nproc) RealMemory=4000 State=UNKNOWN
PartitionName=local Nodes=$host Default=YES MaxTime=INFINITE State=UP
CONF
    munge -n > /dev/null 2>&1 || su -s /bin/sh munge -c /usr/sbin/munged
    /usr/sbin/slurmctld -f "$dir/slurm.conf"
    /usr/sbin/slurmd -f "$dir/slurm.conf"
    echo "started; export SLURM_CONF=$dir/slurm.conf, then sinfo" ;;
stop)
    for d in slurmd slurmctld; do [ -f "$dir/$d.pid" ] && kill "$(cat "$dir/$d.pid")" 2>/dev/null || true; done
    echo "stopped" ;;
*)
    echo "usage: $0 start|stop" >&2; exit 2 ;;
esac
