#!/usr/bin/env bash
# Run the ROS tests N times in a row under parallel CPU load; fail on any failure.
#
#   bash tools/soak.sh [N] [pytest args...]     (make soak SOAK_N=20 SOAK_ARGS="-m ros")
#
# SOAK_JOBS (default 1): with 2 or more, each run spreads the test modules over
# that many pytest-xdist workers (-n SOAK_JOBS --dist loadfile: a module stays
# in one worker, each worker on its own ROS domain), more load and shorter runs.
#
# SOAK_LOAD busy loops (default: one per CPU core, `nproc`) run for the whole
# soak at normal priority, started here and killed on exit (also on Ctrl-C or
# failure). Each run's output is in log/soak/run-<i>.log; the
# summary line counts passed and failed runs. Exit status 0 only if every run
# passed.
#
# SOAK_PAUSE_FILE (optional): while that file exists, the soak waits between two
# runs with its busy loops stopped (meanwhile it touches SOAK_PAUSED_FILE, default
# "$SOAK_PAUSE_FILE.paused"),
# so a benchmark can borrow a quiet machine without breaking the series.
#
# A run that crashes (a segfault in the middleware, say) leaves a core file where
# the kernel's core_pattern allows it (the soak raises the core limit for its
# runs): the soak writes gdb's backtrace of every thread next to the run's log
# (run-<i>.gdb.txt, when gdb is installed) and deletes the core. (A segfault of
# the pytest process in rclpy's destroy_node was seen once; faulthandler gives
# only its Python stack.)
set -u
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
N="${1:-20}"
shift || true
ARGS=("$@")
[ ${#ARGS[@]} -eq 0 ] && ARGS=(-m ros)
LOAD="${SOAK_LOAD:-$(nproc)}"
JOBS="${SOAK_JOBS:-1}"
if [ "$JOBS" -gt 1 ]; then ARGS=(-n "$JOBS" --dist loadfile "${ARGS[@]}"); fi
LOGDIR="$ROOT/log/soak"
mkdir -p "$LOGDIR"
# shellcheck disable=SC1091
source "$ROOT/tools/env.sh"

LOADERS=()
stop_load() {
    for pid in "${LOADERS[@]}"; do kill "$pid" 2>/dev/null; done
    for pid in "${LOADERS[@]}"; do wait "$pid" 2>/dev/null; done
    LOADERS=()
}
trap stop_load EXIT
trap 'stop_load; exit 130' INT TERM
start_load() {
    for _ in $(seq 1 "$LOAD"); do
        ( while :; do :; done ) &
        LOADERS+=("$!")
    done
}
pause_if_asked() {
    local f="${SOAK_PAUSE_FILE:-}"
    [ -n "$f" ] && [ -e "$f" ] || return 0
    stop_load
    local marker="${SOAK_PAUSED_FILE:-$f.paused}"
    touch "$marker"
    echo "[soak] paused while $f exists"
    local p=$SECONDS
    while [ -e "$f" ]; do sleep 5; done
    rm -f "$marker"
    echo "[soak] resumed after $((SECONDS - p)) s"
    start_load
}

echo "[soak] $N run(s) of: pytest ${ARGS[*]}  (under $LOAD busy loop(s); logs in $LOGDIR)"
start_load
passed=0; failed=0; t0=$SECONDS
for i in $(seq 1 "$N"); do
    pause_if_asked
    s=$SECONDS
    touch "$LOGDIR/.run-start"
    if (cd "$ROOT" && ulimit -c unlimited 2>/dev/null; \
            OPENBLAS_NUM_THREADS=1 python -m pytest -q -p no:cacheprovider \
            "${ARGS[@]}" > "$LOGDIR/run-$i.log" 2>&1); then
        passed=$((passed + 1)); verdict=ok
    else
        failed=$((failed + 1)); verdict=FAILED
    fi
    # a core dumped by this run (core_pattern "core" or "core.PID": the crashing
    # process's working directory, the repository root for pytest and its children)
    for core in "$ROOT"/core "$ROOT"/core.[0-9]*; do
        [ -f "$core" ] && [ "$core" -nt "$LOGDIR/.run-start" ] || continue
        if command -v gdb > /dev/null; then
            exe="$(file -b "$core" | sed -n "s/.*execfn: '\([^']*\)'.*/\1/p")"
            # a script (the learner's entry point): gdb needs its interpreter
            if [ -f "$exe" ] && [ "$(head -c 2 "$exe")" = '#!' ]; then
                exe="$(head -n 1 "$exe" | sed 's/^#![[:space:]]*//; s/[[:space:]].*//')"
            fi
            echo "core of $(file -b "$core" | sed -n "s/.*from '\([^']*\)'.*/\1/p")," \
                "written $(date -r "$core" '+%F %T')" >> "$LOGDIR/run-$i.gdb.txt"
            gdb -batch -ex 'info sharedlibrary' -ex 'thread apply all bt' \
                "${exe:-$(command -v python)}" "$core" >> "$LOGDIR/run-$i.gdb.txt" 2>&1
            verdict="$verdict (core dumped: backtrace in $LOGDIR/run-$i.gdb.txt)"
        fi
        rm -f "$core"
    done
    echo "[soak] run $i/$N: $verdict in $((SECONDS - s)) s ($(tail -n 1 "$LOGDIR/run-$i.log"))"
done
stop_load
echo "[soak] $passed passed, $failed failed of $N run(s) in $((SECONDS - t0)) s"
[ "$failed" -eq 0 ]
