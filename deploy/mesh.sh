#!/usr/bin/env bash
# A deployment across machines, tried on one: two sites, each a network namespace with its own
# router (the shipped deploy/zenoh/router.json5, real passwords), N workers and a recorder writing
# its own SQLite file; the routers form a mesh over a veth link. An experiment is submitted from
# site A, played by the workers of both sites, recorded by both recorders; the two files are then
# merged and compared. On real hosts, each site is a machine: the same commands without
# `ip netns exec`, the router's address in place of 10.77.0.x (deploy/README.md, "A mesh of
# routers").
#
#   sudo deploy/mesh.sh [EXPERIMENT_FILE] [WORKERS_PER_SITE]   (from the repository's top)
#
# Needs root (ip netns) and the release binary (cargo build --release). Prints the sessions per
# second of the sweep and leaves the databases and logs in $MESH_DIR (default: a fresh temp dir).
set -euo pipefail
file=${1:-deploy/experiments/table1.toml}
workers=${2:-1}
bin=${TUTELAGE:-$PWD/target/release/tutelage}
dir=${MESH_DIR:-$(mktemp -d /tmp/tutelage-mesh.XXXXXX)}
[ -x "$bin" ] || { echo "no $bin: cargo build --release first" >&2; exit 1; }
[ -f "$file" ] || { echo "no experiment file $file" >&2; exit 1; }
[ "$(id -u)" = 0 ] || { echo "mesh.sh needs root (network namespaces)" >&2; exit 1; }
ns_a=tutelage-a-$$ ns_b=tutelage-b-$$
ip_a=10.77.0.1 ip_b=10.77.0.2
pids=()
cleanup() {
  for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
  sleep 1
  for p in "${pids[@]}"; do kill -KILL "$p" 2>/dev/null || true; done
  ip netns del "$ns_a" 2>/dev/null || true
  ip netns del "$ns_b" 2>/dev/null || true
}
trap cleanup EXIT

# The two sites and the link between them.
ip netns add "$ns_a"; ip netns add "$ns_b"
ip link add "veth-a-$$" type veth peer name "veth-b-$$"
ip link set "veth-a-$$" netns "$ns_a"; ip link set "veth-b-$$" netns "$ns_b"
ip -n "$ns_a" addr add "$ip_a/24" dev "veth-a-$$"; ip -n "$ns_b" addr add "$ip_b/24" dev "veth-b-$$"
for ns in "$ns_a" "$ns_b"; do ip -n "$ns" link set lo up; done
ip -n "$ns_a" link set "veth-a-$$" up; ip -n "$ns_b" link set "veth-b-$$" up

# The deployment's own files, with passwords of this run's own.
pw() { head -c 18 /dev/urandom | base64 | tr -d '/+='; }
# Every user a password of its own (deploy/zenoh/credentials.txt lists them); the recorders, the
# workers and the submitter join with their roles' files.
p_router=$(pw)
: > "$dir/credentials.txt"; chmod 600 "$dir/credentials.txt"
while IFS=: read -r user _; do
  p=$(pw); [ "$user" = router ] && p=$p_router
  echo "$user:$p" >> "$dir/credentials.txt"
  if [ -f "deploy/zenoh/roles/$user.json5" ]; then
    sed "s/change-me-$user/$p/" "deploy/zenoh/roles/$user.json5" > "$dir/$user.json5"
  fi
done < deploy/zenoh/credentials.txt
# Each router has a fixed Zenoh id, and each lets the other's traffic through: the connecting
# router authenticates with its user, but the router it connects to does not, so the link is
# known on the connecting side by the other's id (deploy/README.md, "A mesh of routers").
zid_a=a1a1a1a1a1a1a1a1a1a1a1a1a1a1a1a1 zid_b=b2b2b2b2b2b2b2b2b2b2b2b2b2b2b2b2
for name in a b; do
  zid=zid_$name
  sed -e "s/change-me-router/$p_router/" -e "s#deploy/zenoh/credentials.txt#$dir/credentials.txt#" \
      -e "s/^  mode: \"router\",/  mode: \"router\",\n  id: \"${!zid}\",/" \
      -e "s/^      { id: \"lab\", usernames: \[\"lab\"\] },/&\n      { id: \"routers\", usernames: [\"router\"] },\n      { id: \"router-links\", zids: [\"$zid_a\", \"$zid_b\"] },/" \
      -e "s/^      { rules: \[.*\"say-lab\"\], subjects: \[\"lab\"\] },/&\n      { rules: [\"relay\"], subjects: [\"routers\", \"router-links\"] },/" \
      deploy/zenoh/router.json5 > "$dir/router-$name.json5"
  grep -q 'subjects: \["routers", "router-links"\]' "$dir/router-$name.json5" && grep -q router-links "$dir/router-$name.json5" || { echo "could not adapt deploy/zenoh/router.json5" >&2; exit 1; }
done

site() { # NS IP NAME: the router, the recorder and the workers of one site
  local ns=$1 ip=$2 name=$3; shift 3
  ip netns exec "$ns" "$bin" router --config "$dir/router-$name.json5" --listen "tcp/$ip:7447" "$@" \
    > "$dir/router-$name.log" 2>&1 & pids+=($!)
  sleep 1
  local join=(--client --connect "tcp/$ip:7447" --zenoh-config)
  ip netns exec "$ns" "$bin" recorder "${join[@]}" "$dir/recorder.json5" --db "$dir/$name.db" --priority normal > "$dir/recorder-$name.log" 2>&1 & pids+=($!)
  for i in $(seq "$workers"); do
    ip netns exec "$ns" "$bin" worker "${join[@]}" "$dir/worker.json5" > "$dir/worker-$name-$i.log" 2>&1 & pids+=($!)
  done
}
site "$ns_a" "$ip_a" a
site "$ns_b" "$ip_b" b --connect "tcp/$ip_a:7447"
sleep 3

echo "mesh: 2 sites ($ns_a $ip_a, $ns_b $ip_b), each a router, a recorder and $workers worker(s); $dir"
t0=$(date +%s.%N)
ip netns exec "$ns_a" "$bin" experiment "$file" --client --connect "tcp/$ip_a:7447" \
  --zenoh-config "$dir/lab.json5" --window 64 > "$dir/experiment.out" 2> "$dir/experiment.log"
t1=$(date +%s.%N)
grep -E "played by|sessions ended in" "$dir/experiment.log"
sessions=$(grep -oE '[0-9]+ sessions ended in' "$dir/experiment.log" | grep -oE '^[0-9]+')
python3 -c "print(f'mesh: {$sessions} sessions in {$t1-$t0:.2f} s = {$sessions/($t1-$t0):.0f} sessions/s')"
# Stop the recorders (they commit what they have), then merge the two sites' files.
for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
wait 2>/dev/null || true
pids=()
for name in a b; do
  echo "site $name recorded $(sqlite3 "$dir/$name.db" 'SELECT COUNT(*) FROM runs' 2>/dev/null || echo '?') runs"
done
"$bin" merge "$dir/merged.db" "$dir/a.db" "$dir/b.db"
"$bin" compare --db "$dir/merged.db" | head -12
