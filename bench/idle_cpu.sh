#!/usr/bin/env bash
# CPU of one compose service's container over a window, from its cgroup (v1 cpuacct or v2
# cpu.stat), and of the Docker daemons that run its healthchecks (dockerd and containerd;
# the container's shim; the shim's reaped children: runc and every process a healthcheck
# exec'd, whose time the container's cgroup also counts, added when each exits), in CPU
# seconds per minute of the window.
#   bench/idle_cpu.sh PROJECT [SERVICE=worker] [SECONDS=60]
set -euo pipefail
project=$1 service=${2:-worker} seconds=${3:-60}
id=$(docker compose -p "$project" ps -q "$service" | head -1)
[ -n "$id" ] || { echo "no running $service in project $project" >&2; exit 1; }

container_ns() {
    local v1=/sys/fs/cgroup/cpuacct/docker/$id/cpuacct.usage
    if [ -r "$v1" ]; then cat "$v1"; return; fi
    local v2
    v2=$(find /sys/fs/cgroup -maxdepth 3 -type d -name "*$id*" | head -1)
    awk '/^usage_usec/ {print $2 * 1000}' "$v2/cpu.stat"
}

ticks() {  # $1 = fields of /proc/PID/stat after the name: 12-13 own, 14-15 reaped children
    local total=0 pid
    for pid in "${@:2}"; do
        [ -r "/proc/$pid/stat" ] || continue
        total=$((total + $(sed 's/^.*) //' "/proc/$pid/stat" | awk "{print $1}")))
    done
    echo "$total"
}

sample() {  # container ns, dockerd + containerd ticks, shim own ticks, shim children ticks
    local daemons shim
    daemons=$(pgrep -x 'dockerd|containerd' | tr '\n' ' ')
    shim=$(pgrep -f "containerd-shim.*-id $id" | tr '\n' ' ')
    # shellcheck disable=SC2086
    echo "$(container_ns) $(ticks '$12 + $13' $daemons) $(ticks '$12 + $13' $shim) $(ticks '$14 + $15' $shim)"
}

hz=$(getconf CLK_TCK)
read -r c0 d0 s0 k0 <<<"$(sample)"
t0=$(date +%s.%N)
sleep "$seconds"
read -r c1 d1 s1 k1 <<<"$(sample)"
t1=$(date +%s.%N)
awk -v c="$((c1 - c0))" -v d="$((d1 - d0))" -v s="$((s1 - s0))" -v k="$((k1 - k0))" \
    -v hz="$hz" -v t0="$t0" -v t1="$t1" -v name="$project/$service" \
    -v load="$(cut -d' ' -f1-3 /proc/loadavg)" 'BEGIN {
    m = 60 / (t1 - t0)
    printf "%s over %.1f s (load %s), CPU s per minute: container %.3f", name, t1 - t0, load, c / 1e9 * m
    printf ", dockerd+containerd %.2f, shim %.2f, shim children (runc, exec'"'"'d checks) %.2f\n",
        d / hz * m, s / hz * m, k / hz * m
}'
