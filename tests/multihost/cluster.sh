#!/usr/bin/env bash
# A Docker Swarm of N engines on this one machine, to try the testbed's multi-host mode.
#
# Why: a real multi-host lab (StarBED) has one engine per machine joined as a swarm; here each
# extra engine gets its own network namespace (its own IP stack, iptables, docker0, VXLAN port)
# and its own hostname, joined to the host by a veth on a private bridge, so the swarm sees N
# machines. Only the network and UTS namespaces are separate: the engines share the host's mount
# namespace and cgroups, so their mounts appear in the host's mount table and `down` unmounts them.
#
# Usage (as root):
#   cluster.sh up N [IMAGE ...]   start node1..nodeN (node1 the manager), copy IMAGEs into each
#   cluster.sh down               remove every trace (safe to run twice and after a crash)
#   cluster.sh status             one line per node; exit 0 only if every node is in the swarm
#   cluster.sh env                `export DOCKER_HOST=...` for the manager, to `eval`
#   cluster.sh crash K            node K's machine crashes (cut off, every process killed)
#
# Fixed names and places (node K, K = 1..N):
#   /var/lib/rune-cluster/nodeK        data-root; also daemon.json and dockerd.log
#   /run/rune-cluster/nodeK            exec-root (containerd, netns bind mounts, ...)
#   /run/rune-cluster/nodeK.pid        dockerd's pid file
#   /run/rune-cluster/nodeK.sock       dockerd's socket (unix:///run/rune-cluster/nodeK.sock)
#   netns rune-nodeK, veth rcl-nodeK (host side) <-> eth0 (inside), address 10.199.0.(10+K)/24
#   bridge runecl0 with 10.199.0.1/24; one iptables rule: FORWARD -i runecl0 -o runecl0 ACCEPT
# Env: RUNE_CLUSTER_TIMEOUT (seconds to wait for an engine or for Ready, default 90),
#      RUNE_CLUSTER_SOURCE (the engine images are copied from, default the host's own socket:
#      not $DOCKER_HOST, which may point at node1 after `eval "$(cluster.sh env)"`).
set -euo pipefail

readonly RUN_DIR=/run/rune-cluster
readonly STATE_DIR=/var/lib/rune-cluster
readonly BRIDGE=runecl0
readonly SUBNET_PREFIX=10.199.0
readonly HOST_ADDR=$SUBNET_PREFIX.1
readonly MAX_NODES=50
readonly HOST_DAEMON_JSON=/etc/docker/daemon.json
readonly TIMEOUT=${RUNE_CLUSTER_TIMEOUT:-90}
readonly SOURCE=${RUNE_CLUSTER_SOURCE:-unix:///var/run/docker.sock}
# The one FORWARD rule we add: the host engine sets FORWARD's policy to DROP and br_netfilter is
# loaded, so frames bridged between two ports of runecl0 (swarm's TCP 2377/7946, gossip UDP 7946,
# VXLAN UDP 4789) go through iptables' FORWARD chain and would be dropped without it. The
# comment marks it as ours. Nothing else is needed: the nodes talk only to each other over the
# bridge (no NAT, no route out), and the host reaches the engines by their unix sockets.
readonly FORWARD_RULE=(FORWARD -i "$BRIDGE" -o "$BRIDGE" -m comment --comment rune-cluster
  -j ACCEPT)

log() { echo "cluster.sh: $*" >&2; }
# An `up` that fails leaves what it made, for its logs; the hint says how to remove it.
FAIL_HINT=""
die() {
  log "error: $*"
  if [[ -n $FAIL_HINT ]]; then log "$FAIL_HINT"; fi
  exit 1
}

# Names and places of node K, one function each so that every command spells them the same way.
node_name() { echo "node$1"; }
netns_name() { echo "rune-node$1"; }
veth_name() { echo "rcl-node$1"; }
node_addr() { echo "$SUBNET_PREFIX.$((10 + $1))"; }
node_sock() { echo "$RUN_DIR/node$1.sock"; }
node_pidfile() { echo "$RUN_DIR/node$1.pid"; }
node_exec_root() { echo "$RUN_DIR/node$1"; }
node_data_root() { echo "$STATE_DIR/node$1"; }
node_config() { echo "$STATE_DIR/node$1/daemon.json"; }
node_log() { echo "$STATE_DIR/node$1/dockerd.log"; }

# The docker CLI against node K (never the user's DOCKER_HOST or context).
dk() {
  local k=$1
  shift
  docker -H "unix://$(node_sock "$k")" "$@"
}

# The docker CLI against the engine images come from.
dsrc() { docker -H "$SOURCE" "$@"; }

need_root_and_tools() {
  [[ $(id -u) == 0 ]] || die "must run as root (network namespaces, a bridge, iptables, dockerd)"
  local t
  for t in docker dockerd ip iptables nsenter unshare setsid timeout flock python3 sha256sum; do
    command -v "$t" >/dev/null || die "command '$t' not found (Debian: docker.io iproute2" \
      "iptables util-linux coreutils)"
  done
}

# One cluster.sh at a time: two concurrent `up`s would start two dockerds on one data-root. The
# lock is on this script's own file, so it leaves nothing behind; without_our_fds keeps the
# dockerds from inheriting it.
take_lock() {
  exec 9<"${BASH_SOURCE[0]}"
  flock -w 600 9 \
    || die "another cluster.sh is still running after 600 s (lock on ${BASH_SOURCE[0]})"
}

# Run a command with every inherited fd above 2 closed: a daemon started from here must not keep
# our files open (our lock, or a pipe of a caller such as pytest, which would then wait forever
# for EOF). Call it in a subshell: it closes the fds of the shell it runs in.
without_our_fds() {
  local fd
  for fd in "/proc/$BASHPID/fd/"*; do
    fd=${fd##*/}
    if ((fd > 2)); then eval "exec $fd>&-"; fi
  done
  "$@"
}

# Numbers K of every node something is left of (dirs, netns, veths), sorted: `down` and `status`
# find a partial cluster this way, whatever step a crash stopped at.
known_nodes() {
  local p
  {
    for p in "$RUN_DIR"/node* "$STATE_DIR"/node*; do
      [[ -e $p ]] || continue
      p=${p##*/node}
      p=${p%%.*}
      if [[ $p =~ ^[0-9]+$ ]]; then echo "$p"; fi
    done
    ip netns list 2>/dev/null | sed -n 's/^rune-node\([0-9][0-9]*\)\( .*\)\{0,1\}$/\1/p'
    ip -o link show 2>/dev/null | sed -n 's/^[0-9]*: rcl-node\([0-9][0-9]*\)[@:].*/\1/p'
  } | sort -nu
}

# A value of the host engine's own daemon.json (empty when absent), with jq or else python3.
host_setting() {
  local key=$1
  [[ -r $HOST_DAEMON_JSON ]] || return 0
  if command -v jq >/dev/null; then
    jq -r --arg k "$key" '.[$k] // empty' "$HOST_DAEMON_JSON"
  else
    python3 -c 'import json,sys; v=json.load(open(sys.argv[1])).get(sys.argv[2]); \
print("" if v is None else v)' "$HOST_DAEMON_JSON" "$key"
  fi
}

# Node K's daemon.json: its own data-root, exec-root, pidfile and socket, plus the host's
# storage-driver (overlay2 cannot stack on this machine's root, fuse-overlayfs can) and mtu.
# deprecated-key-path: Engine 20.10 otherwise keeps its identity key in /etc/docker/key.json,
# shared with the host engine (every node would have the host's engine ID, and a first node on a
# machine without one would leave that file behind).
write_config() {
  local k=$1 driver mtu
  driver=$(host_setting storage-driver)
  [[ -n $driver ]] || driver=$(dsrc info --format '{{.Driver}}' 2>/dev/null) || true
  mtu=$(host_setting mtu)
  python3 - "$(node_config "$k")" "$(node_data_root "$k")" "$(node_exec_root "$k")" \
    "$(node_pidfile "$k")" "unix://$(node_sock "$k")" "$driver" "$mtu" <<'EOF'
import json, sys
path, data_root, exec_root, pidfile, host, driver, mtu = sys.argv[1:]
config = {"data-root": data_root, "exec-root": exec_root, "pidfile": pidfile, "hosts": [host],
          "deprecated-key-path": data_root + "/key.json"}
if driver:
    config["storage-driver"] = driver
if mtu:
    config["mtu"] = int(mtu)
with open(path, "w") as f:
    json.dump(config, f, indent=2)
    f.write("\n")
EOF
}

# The bridge the nodes' veths hang off, with the host's address on it, and our FORWARD rule.
ensure_bridge() {
  if ! ip link show "$BRIDGE" >/dev/null 2>&1; then
    ip link add "$BRIDGE" type bridge || die "could not create bridge $BRIDGE"
  fi
  ip addr replace "$HOST_ADDR/24" dev "$BRIDGE"
  ip link set "$BRIDGE" up
  if ! iptables -C "${FORWARD_RULE[@]}" 2>/dev/null; then
    iptables -I "${FORWARD_RULE[@]}" || die "could not add iptables rule ${FORWARD_RULE[*]}"
  fi
}

# Node K's network namespace, joined to the bridge by a veth, with its address and a default
# route via the host (so an engine that looks for a default route finds one).
ensure_netns() {
  local k=$1 ns veth
  ns=$(netns_name "$k")
  veth=$(veth_name "$k")
  [[ -e /run/netns/$ns ]] || ip netns add "$ns" || die "could not create netns $ns"
  ip -n "$ns" link set lo up
  if ! ip link show "$veth" >/dev/null 2>&1; then
    ip link add "$veth" type veth peer name eth0 netns "$ns" \
      || die "could not create veth $veth <-> $ns:eth0"
  fi
  ip link set "$veth" master "$BRIDGE" up
  ip -n "$ns" addr replace "$(node_addr "$k")/24" dev eth0
  ip -n "$ns" link set eth0 up
  ip -n "$ns" route replace default via "$HOST_ADDR" dev eth0
}

# The pid in node K's pid file if that process is node K's dockerd (not a reused pid, never the
# host's engine: its command line must name node K's own config file); else nothing.
node_dockerd_pid() {
  local k=$1 pid pidfile cmdline
  pidfile=$(node_pidfile "$k")
  [[ -r $pidfile ]] || return 0
  pid=$(<"$pidfile")
  [[ $pid =~ ^[0-9]+$ ]] || return 0
  cmdline=$(tr '\0' ' ' 2>/dev/null <"/proc/$pid/cmdline") || return 0
  if [[ $cmdline == *dockerd*"--config-file $(node_config "$k")"* ]]; then echo "$pid"; fi
}

# Whether node K's engine answers (within 10 s: a wedged engine must not hang status or down).
engine_answers() {
  timeout 10 docker -H "unix://$(node_sock "$1")" info --format '{{.ID}}' >/dev/null 2>&1
}

# Start node K's dockerd detached: in its netns (nsenter, not `ip netns exec`, which remounts
# /sys and dockerd then stops with "Devices cgroup isn't mounted"), with a UTS namespace of its
# own whose hostname is nodeK (the swarm's node.hostname), its own session, no terminal, output
# to its log, and none of our fds. DOCKER_SERVICE_PREFER_OFFLINE_IMAGE=1: a swarm task otherwise
# tries to pull its image even when the node has it, and with no registry reachable it sits in
# "preparing" for minutes (measured here: 30 services, all ~195 s) before using the local one.
start_engine() {
  local k=$1 name
  name=$(node_name "$k")
  mkdir -p "$(node_data_root "$k")" "$(node_exec_root "$k")"
  write_config "$k"
  # shellcheck disable=SC2016  # $1 and $2 are the inner sh's own arguments
  local inner='hostname "$1" && DOCKER_SERVICE_PREFER_OFFLINE_IMAGE=1 exec dockerd --config-file "$2"'
  (without_our_fds setsid -f nsenter --net="/run/netns/$(netns_name "$k")" unshare --uts \
    sh -c "$inner" sh "$name" "$(node_config "$k")" \
    </dev/null >>"$(node_log "$k")" 2>&1)
}

# Wait until node K's engine answers on its socket; fail early, with its log, if it died.
wait_engine() {
  local k=$1 start=$SECONDS name hostname
  name=$(node_name "$k")
  until engine_answers "$k"; do
    # The pid file appears once dockerd is under way: after a few seconds its absence means the
    # engine exited (a bad config, a taken socket, ...), and waiting longer would only hide why.
    if ((SECONDS - start > 5)) && [[ -z $(node_dockerd_pid "$k") ]] && ! engine_answers "$k"; then
      tail -n 20 "$(node_log "$k")" >&2 || true
      die "$name's dockerd exited (log above: $(node_log "$k"))"
    fi
    if ((SECONDS - start > TIMEOUT)); then
      tail -n 20 "$(node_log "$k")" >&2 || true
      die "$name's dockerd did not answer on $(node_sock "$k") within $TIMEOUT s" \
        "(log above: $(node_log "$k"))"
    fi
    sleep 0.3
  done
  hostname=$(dk "$k" info --format '{{.Name}}')
  [[ $hostname == "$name" ]] || die "$name's engine reports hostname '$hostname', not '$name'"
}

swarm_state() { dk "$1" info --format '{{.Swarm.LocalNodeState}}' 2>/dev/null || echo down; }

# node1 creates the swarm (if it is not in one yet), the others join it as workers.
form_swarm() {
  local n=$1 k state token
  state=$(swarm_state 1)
  if [[ $state != active ]]; then
    dk 1 swarm init --advertise-addr "$(node_addr 1)" --listen-addr "$(node_addr 1):2377" \
      >/dev/null || die "swarm init on node1 failed (state was '$state')"
  fi
  token=$(dk 1 swarm join-token -q worker) || die "could not read the worker join token on node1"
  local pids=()
  for ((k = 2; k <= n; k++)); do
    state=$(swarm_state "$k")
    [[ $state == active ]] && continue
    if [[ $state == error || $state == pending ]]; then
      dk "$k" swarm leave --force >/dev/null 2>&1 || true
    fi
    # In parallel: each join waits for the manager to accept it (a few seconds each).
    (dk "$k" swarm join --token "$token" --advertise-addr "$(node_addr "$k")" \
      --listen-addr "$(node_addr "$k"):2377" "$(node_addr 1):2377" >/dev/null \
      || die "node$k could not join the swarm at $(node_addr 1):2377") &
    pids+=($!)
  done
  local pid failed=0
  for pid in "${pids[@]}"; do wait "$pid" || failed=1; done
  ((failed == 0)) || die "a node could not join the swarm (see above)"
}

# Wait until the manager lists node1..nodeN as Ready.
wait_ready() {
  local n=$1 deadline k listing missing
  deadline=$((SECONDS + TIMEOUT))
  while :; do
    listing=$(dk 1 node ls --format '{{.Hostname}} {{.Status}}' 2>/dev/null || true)
    missing=()
    for ((k = 1; k <= n; k++)); do
      grep -qx "node$k Ready" <<<"$listing" || missing+=("node$k")
    done
    ((${#missing[@]} == 0)) && return 0
    if ((SECONDS > deadline)); then
      die "not Ready within $TIMEOUT s: ${missing[*]}; the manager lists:" \
        "$(tr '\n' ';' <<<"$listing")"
    fi
    sleep 0.5
  done
}

# Copy IMAGEs from the source engine into node K, skipping those it already has (same image id).
load_images_into() {
  local k=$1 img src_id node_id
  shift
  local missing=()
  for img in "$@"; do
    src_id=$(dsrc image inspect --format '{{.Id}}' "$img")
    node_id=$(dk "$k" image inspect --format '{{.Id}}' "$img" 2>/dev/null || true)
    [[ $node_id == "$src_id" ]] || missing+=("$img")
  done
  ((${#missing[@]})) || return 0
  log "node$k: loading ${missing[*]}"
  dsrc save "${missing[@]}" | dk "$k" load -q >/dev/null \
    || die "could not copy ${missing[*]} into node$k" \
      "(docker -H $SOURCE save | docker -H unix://$(node_sock "$k") load)"
}

# Every image into every node, the nodes in parallel (one `docker save` of all missing images
# per node: the images share most layers, so that is much less than one save per image).
load_images() {
  local n=$1 k
  shift
  (($#)) || return 0
  local pids=() pid failed=0
  for ((k = 1; k <= n; k++)); do
    load_images_into "$k" "$@" &
    pids+=($!)
  done
  for pid in "${pids[@]}"; do wait "$pid" || failed=1; done
  ((failed == 0)) || die "loading images failed (see above)"
}

cmd_up() {
  local n=${1:-}
  if ! [[ $n =~ ^[0-9]+$ ]] || ((n < 1 || n > MAX_NODES)); then
    die "usage: cluster.sh up N [IMAGE ...] with N in 1..$MAX_NODES (got '${n}')"
  fi
  shift
  need_root_and_tools
  take_lock
  local start=$SECONDS k img
  # Before anything is made: a misspelt image must not leave a cluster behind.
  for img in "$@"; do
    dsrc image inspect "$img" >/dev/null 2>&1 \
      || die "image $img is not in the source engine $SOURCE (for the testbed's: make images)"
  done
  for k in $(known_nodes); do
    ((k <= n)) || die "node$k exists: the cluster was made with more than $n nodes;" \
      "run 'cluster.sh down' first to change its size"
  done
  FAIL_HINT="what was made stays, with each engine's log in $STATE_DIR/nodeK/dockerd.log;"
  FAIL_HINT+=" 'cluster.sh down' removes it all"
  mkdir -p "$RUN_DIR" "$STATE_DIR"
  ensure_bridge
  for ((k = 1; k <= n; k++)); do
    ensure_netns "$k"
    if [[ -z $(node_dockerd_pid "$k") ]] && ! engine_answers "$k"; then start_engine "$k"; fi
  done
  for ((k = 1; k <= n; k++)); do wait_engine "$k"; done
  form_swarm "$n"
  wait_ready "$n"
  log "$n nodes Ready after $((SECONDS - start)) s"
  load_images "$n" "$@"
  log "up: $n nodes in $((SECONDS - start)) s; manager: unix://$(node_sock 1)"
}

# Kill a process and everything under it, leaves first (a container's init under its shim would
# otherwise be handed to pid 1 and live on).
kill_tree() {
  local pid=$1 child
  local children
  children=$(cat "/proc/$pid/task/"*/children 2>/dev/null || true)
  for child in $children; do kill_tree "$child"; done
  kill -KILL "$pid" 2>/dev/null || true
}

# Every process left of node K after its dockerd is gone: those in its netns (containerd,
# shims, fuse-overlayfs, docker-proxy), and the containers' own processes, found by their
# cgroup (named by container id under the engine's cgroup parent).
node_leftover_pids() {
  local k=$1 ns ids
  ns=$(netns_name "$k")
  # (never the host's own netns, whatever the file names: that would be every process here)
  if [[ -e /run/netns/$ns ]] \
    && [[ $(stat -L -c %i "/run/netns/$ns") != $(stat -L -c %i "/proc/$$/ns/net") ]]; then
    ip netns pids "$ns" 2>/dev/null || true
  fi
  ids=$(ls "$(node_data_root "$k")/containers" 2>/dev/null || true)
  if [[ -n $ids ]]; then
    grep -l -F "$ids" /proc/[0-9]*/cgroup 2>/dev/null | cut -d/ -f3 || true
  fi
}

# The pids on stdin that are alive: neither gone nor a zombie (which only waits to be reaped, and
# still shows its old cgroup), nor this script.
live_pids() {
  local pid state
  while read -r pid; do
    [[ $pid == "$$" ]] && continue
    state=$(sed 's/.*) //; s/ .*//' 2>/dev/null "/proc/$pid/stat") || continue
    if [[ -n $state && $state != Z ]]; then echo "$pid"; fi
  done
}

# A killed containerd-shim leaves its socket in /run/containerd/s, named by the sha256 of
# "<containerd's address>/<namespace>/<container id>" (containerd 1.6); remove those of node K's
# containers, which only a crash leaves (a shim that exits normally removes its own).
remove_shim_sockets() {
  local k=$1 dir id hash
  dir=$(node_data_root "$k")/containers
  [[ -d $dir ]] || return 0
  for id in "$dir"/*; do
    id=${id##*/}
    [[ $id =~ ^[0-9a-f]{64}$ ]] || continue
    hash=$(printf '%s' "$(node_exec_root "$k")/containerd/containerd.sock/moby/$id" | sha256sum)
    rm -f "/run/containerd/s/${hash%% *}"
  done
}

# Take node K out of the swarm and remove its containers (so their mounts and netns go cleanly,
# and dockerd need not stop each one with a 15 s grace period).
leave_swarm() {
  local k=$1 ids
  engine_answers "$k" || return 0
  timeout 30 docker -H "unix://$(node_sock "$k")" swarm leave --force >/dev/null 2>&1 || true
  ids=$(timeout 30 docker -H "unix://$(node_sock "$k")" ps -aq 2>/dev/null || true)
  if [[ -n $ids ]]; then
    # shellcheck disable=SC2086  # one id a word
    timeout 60 docker -H "unix://$(node_sock "$k")" rm -f $ids >/dev/null 2>&1 || true
  fi
}

# Stop node K's engine: SIGTERM its dockerd by its own pid file and wait for it to exit (it stops
# its containerd), then kill whatever of the node is still alive (all of it after a crash).
stop_engine() {
  local k=$1 pid deadline
  pid=$(node_dockerd_pid "$k")
  if [[ -n $pid ]]; then
    kill -TERM "$pid" 2>/dev/null || true
    deadline=$((SECONDS + 30))
    while kill -0 "$pid" 2>/dev/null && ((SECONDS < deadline)); do sleep 0.2; done
    if kill -0 "$pid" 2>/dev/null; then
      log "node$k: dockerd $pid still alive after 30 s; killing it"
      kill_tree "$pid"
    fi
  fi
  local left tries
  for tries in 1 2 3; do
    left=$(node_leftover_pids "$k" | sort -u | live_pids)
    [[ -n $left ]] || break
    log "node$k: killing leftover processes $(tr '\n' ' ' <<<"$left")(try $tries)"
    for pid in $left; do kill_tree "$pid"; done
    sleep 0.5
  done
  remove_shim_sockets "$k"
}

# Mount points under our two directories, deepest first.
our_mounts() {
  awk -v a="$RUN_DIR" -v b="$STATE_DIR" '
    { p = $5; gsub(/\\040/, " ", p) }
    index(p, a "/") == 1 || p == a || index(p, b "/") == 1 || p == b { print length(p), p }
  ' /proc/self/mountinfo | sort -rn | cut -d' ' -f2-
}

# Unmount everything the engines left (netns/default and the overlay sandboxes under the
# exec-root, fuse-overlayfs layers under the data-root); lazily if a plain umount is refused.
unmount_all() {
  local m tries
  for tries in 1 2 3 4 5; do
    [[ -n $(our_mounts) ]] || return 0
    while IFS= read -r m; do
      umount "$m" 2>/dev/null || umount -l "$m" 2>/dev/null || true
    done < <(our_mounts)
  done
  [[ -z $(our_mounts) ]] || die "still mounted: $(our_mounts | tr '\n' ' ')"
}

# Run FUNCTION K for every K given, all at once, and wait for all of them.
run_parallel() {
  local fn=$1 k pids=() pid failed=0
  shift
  for k in "$@"; do
    "$fn" "$k" &
    pids+=($!)
  done
  for pid in "${pids[@]}"; do wait "$pid" || failed=1; done
  return "$failed"
}

cmd_down() {
  need_root_and_tools
  take_lock
  local start=$SECONDS k nodes=() workers=()
  mapfile -t nodes < <(known_nodes)
  for k in "${nodes[@]}"; do
    if ((k != 1)); then workers+=("$k"); fi
  done
  # The workers (in parallel) before the manager: each leaves a swarm that still has its manager.
  run_parallel leave_swarm "${workers[@]}"
  if ((${#workers[@]} < ${#nodes[@]})); then leave_swarm 1; fi
  run_parallel stop_engine "${nodes[@]}"
  unmount_all
  for k in "${nodes[@]}"; do
    if [[ -e /run/netns/$(netns_name "$k") ]]; then
      ip netns del "$(netns_name "$k")" || die "could not delete netns $(netns_name "$k")"
    fi
    # Usually gone with its netns already (its peer was in it), but that happens asynchronously.
    ip link del "$(veth_name "$k")" 2>/dev/null || true
  done
  if ip link show "$BRIDGE" >/dev/null 2>&1; then
    ip link del "$BRIDGE" || die "could not delete bridge $BRIDGE"
  fi
  while iptables -C "${FORWARD_RULE[@]}" 2>/dev/null; do iptables -D "${FORWARD_RULE[@]}"; done
  # --one-file-system: never follow a mount we failed to see into a file system not ours.
  [[ -z $(our_mounts) ]] || die "refusing to delete $RUN_DIR and $STATE_DIR: still mounted"
  rm -rf --one-file-system "$RUN_DIR" "$STATE_DIR"
  check_nothing_left
  log "down: ${#nodes[@]} nodes removed in $((SECONDS - start)) s"
}

# What `down` promises: no process, mount, netns, link, iptables rule or file of the cluster.
check_nothing_left() {
  local left=() k
  for k in $(known_nodes); do left+=("node$k (dir, netns or veth)"); done
  ip link show "$BRIDGE" >/dev/null 2>&1 && left+=("link $BRIDGE")
  iptables -S FORWARD 2>/dev/null | grep -q -e "$BRIDGE" -e rune-cluster \
    && left+=("iptables rule on $BRIDGE")
  [[ -n $(our_mounts) ]] && left+=("mounts: $(our_mounts | tr '\n' ' ')")
  grep -l -s -F -e "$STATE_DIR/" -e "$RUN_DIR/" /proc/[0-9]*/cmdline >/dev/null \
    && left+=("processes naming $STATE_DIR or $RUN_DIR")
  [[ -e $RUN_DIR || -e $STATE_DIR ]] && left+=("$RUN_DIR or $STATE_DIR")
  ((${#left[@]} == 0)) || die "down left: ${left[*]}"
}

cmd_status() {
  local k nodes up=1 state manager
  nodes=$(known_nodes)
  [[ -n $nodes ]] || { log "no cluster (nothing under $RUN_DIR, no rune-node* netns)"; exit 1; }
  for k in $nodes; do
    if engine_answers "$k"; then
      read -r state manager < <(timeout 10 docker -H "unix://$(node_sock "$k")" info --format \
        '{{.Swarm.LocalNodeState}} {{if .Swarm.ControlAvailable}}manager{{else}}worker{{end}}')
    else
      state=down manager=-
    fi
    [[ $state == active ]] || up=0
    printf '%-7s %-34s %-12s %s %s\n' "node$k" "unix://$(node_sock "$k")" "$(node_addr "$k")" \
      "$state" "$manager"
  done
  ((up == 1))
}

cmd_env() {
  [[ -S $(node_sock 1) ]] || die "the cluster is not up (no $(node_sock 1))"
  echo "export DOCKER_HOST=unix://$(node_sock 1)"
  # each node's engine socket, for the testbed's agent on it (a swarm template per node)
  echo "export RUNE_NODE_SOCKET='$RUN_DIR/{{.Node.Hostname}}.sock'"
}

# Node K's machine crashes: cut off from the others at once, then its engine and everything it
# ran killed (no clean shutdown, no leaving the swarm). `down` still removes what is left.
cmd_crash() {
  need_root_and_tools
  local k=${1:-}
  if ! [[ $k =~ ^[0-9]+$ && -e $(node_config "$k") ]]; then
    die "usage: cluster.sh crash K (K: a node of the cluster)"
  fi
  ip link set "$(veth_name "$k")" down 2>/dev/null || true
  local pid left
  pid=$(node_dockerd_pid "$k")
  if [[ -n $pid ]]; then kill_tree "$pid"; fi
  for _ in 1 2 3; do
    left=$(node_leftover_pids "$k" | sort -u | live_pids)
    [[ -n $left ]] || break
    for pid in $left; do kill_tree "$pid"; done
    sleep 0.5
  done
  log "crash: node$k is off the network and its processes are killed"
}

main() {
  local cmd=${1:-}
  shift || true
  case $cmd in
    up) cmd_up "$@" ;;
    down) cmd_down ;;
    status) cmd_status ;;
    env) cmd_env ;;
    crash) cmd_crash "$@" ;;
    *) die "usage: cluster.sh up N [IMAGE ...] | down | status | env | crash K" ;;
  esac
}

main "$@"
