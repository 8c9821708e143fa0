#!/usr/bin/env bash
# The full test suite N times in a row, exactly as CI runs it (`python -m pytest` from the repository
# root), one line per run: "green every time" is a count of consecutive runs, not one run.
#
#   scripts/suite_loop.sh 10                 # ten runs on the machine as it is
#   scripts/suite_loop.sh 3 --stress 60      # three runs with stress-ng holding every core 60 % busy
#
# Stress mode is for timing bugs: a shutdown that overruns its budget, a message that a loaded
# scheduler delays past a timeout. Those show up here, not on a user's busier machine. It uses
# stress-ng where it is installed (apt-get install stress-ng) and plain busy loops otherwise.
# Each run's whole output stays in the log folder (default: a new temp folder); exit status 0 only
# if every run passed.
set -uo pipefail
cd "$(dirname "$0")/.."

runs=10
stress_load=0
log_dir=""
while [ $# -gt 0 ]; do
    case "$1" in
        --stress) stress_load="${2:?--stress needs a load in percent}"; shift ;;
        --logs) log_dir="${2:?--logs needs a folder}"; shift ;;
        [0-9]*) runs="$1" ;;
        *) echo "usage: $0 [RUNS] [--stress PERCENT] [--logs DIR]" >&2; exit 2 ;;
    esac
    shift
done
log_dir="${log_dir:-$(mktemp -d -t bronchovo-suite-XXXX)}"
mkdir -p "$log_dir"

stress_pid=""
stop_stress() { [ -n "$stress_pid" ] && kill -- -"$stress_pid" 2>/dev/null; }
trap stop_stress EXIT
if [ "$stress_load" -gt 0 ]; then
    cores=$(nproc)
    if command -v stress-ng >/dev/null; then
        setsid stress-ng --cpu "$cores" --cpu-load "$stress_load" --quiet >/dev/null 2>&1 &
        what="stress-ng --cpu $cores --cpu-load $stress_load"
    else  # a duty cycle per core: busy for load % of every 100 ms
        setsid python3 -c "
import multiprocessing as mp, time
def spin(load):
    while True:
        end = time.monotonic() + load / 1000
        while time.monotonic() < end: pass
        time.sleep((100 - load) / 1000)
ps = [mp.Process(target=spin, args=($stress_load,)) for _ in range($cores)]
[p.start() for p in ps]; [p.join() for p in ps]
" &
        what="busy loops at $stress_load % on $cores cores"
    fi
    stress_pid=$!
    echo "stress: $what"
fi

echo "suite: $runs runs, logs in $log_dir"
failed=0
for i in $(seq 1 "$runs"); do
    start=$(date +%s)
    python -m pytest -q -p no:cacheprovider >"$log_dir/run-$i.log" 2>&1
    code=$?
    summary=$(grep -E "(passed|failed|error)" "$log_dir/run-$i.log" | tail -n 1)
    echo "run $i/$runs: exit $code in $(( $(date +%s) - start )) s: $summary"
    if [ "$code" -ne 0 ]; then
        failed=$((failed + 1))
        grep -E "^(FAILED|ERROR) " "$log_dir/run-$i.log" | sed 's/^/    /'
    fi
done
echo "suite: $((runs - failed)) of $runs runs green"
[ "$failed" -eq 0 ]
