#!/usr/bin/env bash
# A one-node Ray cluster started from the project's environment, for `ray job submit`.
#
#   cluster/local.sh start [NUM_CPUS]   # head node; job server on http://127.0.0.1:8265
#   cluster/local.sh stop
#
# Jobs run with the `python` that was on PATH where the cluster started, so this puts
# .venv/bin first. Ray 2.61 refuses to start a head node without an auth token: one is
# generated in ~/.ray/auth_token when missing (the job CLI reads it from there).
# Then, from the repo root:
#   .venv/bin/ray job submit --address http://127.0.0.1:8265 --working-dir . -- \
#       python jobs/prepare_data.py --source synth --n 300 -o /abs/path/out
# (the upload honours .gitignore, so .venv, runs/ and data/ stay behind; use an absolute
# output path: the job runs in a copy of the working dir).
set -euo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
export PATH="$repo/.venv/bin:$PATH"
# The cluster's own temp dir: `stop` ends only the processes started under it. (`ray
# stop` would end every Ray process on the machine, private instances included.) Keep
# it short: Ray's socket paths under it must fit in 107 characters.
tmp="${RAY_CLUSTER_TMP:-/tmp/ray-cluster-$(id -u)}"
# a private instance's State API address (img2cadseq.ray_session sets it while one runs):
# the job CLI would send the readiness check there, which refuses this cluster's token
unset RAY_API_SERVER_ADDRESS
case "${1:-}" in
  start)
    [ -s "$HOME/.ray/auth_token" ] || ray get-auth-token --generate >/dev/null
    # RAY_AGENT_PORT: the dashboard agent's port (default 52365, which any other Ray
    # instance on this machine already holds; the cluster then never accepts jobs).
    ray start --head --num-cpus="${2:-$(nproc)}" --dashboard-host=127.0.0.1 --disable-usage-stats \
      --dashboard-agent-listen-port="${RAY_AGENT_PORT:-52365}" --temp-dir="$tmp"
    # `ray start` returns before the job agent has registered ("No available agent to
    # submit job"): wait until a no-op job is accepted.
    for _ in $(seq 90); do
      if ray job submit --address http://127.0.0.1:8265 --no-wait -- true >/dev/null 2>&1; then
        echo "job server ready on http://127.0.0.1:8265"
        exit 0
      fi
      sleep 1
    done
    echo "cluster/local.sh: the job server did not accept jobs within 90 s" >&2
    exit 1
    ;;
  stop)
    pkill -TERM -f -- "$tmp/" || true
    for _ in $(seq 20); do
      pgrep -f -- "$tmp/" >/dev/null || exit 0
      sleep 0.5
    done
    pkill -KILL -f -- "$tmp/" || true
    ;;
  *)
    echo "usage: cluster/local.sh start [NUM_CPUS] | stop" >&2
    exit 2
    ;;
esac
