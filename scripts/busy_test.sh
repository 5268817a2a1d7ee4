#!/usr/bin/env bash
# Runs a command (default: the test command, scripts/test.sh) beside CPU hogs, to show the suite passes on a
# busy machine. Each hog is one busy shell loop at normal priority; they run for the whole command and are
# stopped when it ends (or is interrupted). The 1-minute load average is logged every 30 s.
#
#   bash scripts/busy_test.sh                       # two hogs, bash scripts/test.sh
#   HOGS=3 bash scripts/busy_test.sh bash .ci/run   # three hogs, the CI entry point
#
# At the end it prints the command's exit status, its wall time and the load's median and maximum; the load
# log is left in $BUSY_LOG (default busy_load.log in the current folder).
set -uo pipefail
HOGS="${HOGS:-2}"
LOG="${BUSY_LOG:-$PWD/busy_load.log}"
[ "$#" -gt 0 ] || set -- bash "$(dirname "$0")/test.sh"
case "$HOGS" in ''|*[!0-9]*) echo "busy_test.sh: HOGS must be a whole number, not '$HOGS'" >&2; exit 2 ;; esac

pids=()
stop() { [ "${#pids[@]}" -eq 0 ] || kill "${pids[@]}" 2>/dev/null; wait "${pids[@]}" 2>/dev/null; pids=(); }
trap stop EXIT INT TERM
for _ in $(seq 1 "$HOGS"); do ( while :; do :; done ) & pids+=("$!"); done
( while :; do echo "$(date -u +%H:%M:%S) $(cut -d' ' -f1 /proc/loadavg)"; sleep 30; done ) >"$LOG" &
pids+=("$!")

start=$(date +%s)
"$@"
rc=$?
wall=$(( $(date +%s) - start ))
stop
read -r median max < <(awk '{print $2}' "$LOG" | sort -g | awk '{a[NR]=$1} END {print a[int((NR+1)/2)], a[NR]}')
echo "busy_test.sh: rc $rc, wall ${wall} s, ${HOGS} hogs, load median ${median:-?} max ${max:-?} (log: $LOG)"
exit "$rc"
