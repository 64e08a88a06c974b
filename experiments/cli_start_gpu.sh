#!/bin/bash
# fit-light-params in a fresh process with JAX's GPU preallocation on (its default) and off
# (the CLI's default since session 21), the demo target and guess, warm persistent cache,
# alternating 3 times: the process's wall time and the JSON's time split. Session 21, one
# H100: 3.97-4.01 s with preallocation, 3.20-3.24 s without (docs/performance.md).
#
#     bash experiments/cli_start_gpu.sh      # from the repository root, on a GPU machine
mkdir -p /tmp/fo
export DIFFLIGHT_CACHE_DIR=/tmp/plc
t0=$(date +%s.%N)
python3 -m difflight._cli fit data/demo_target.png --scene data/demo_guess.toml --out /tmp/fo/w.json --force --quiet > /dev/null 2>&1
echo "cold run $(python3 -c "print('%.1f' % ($(date +%s.%N)-$t0))") s"
for k in 1 2 3; do
 for p in true false; do
  t0=$(date +%s.%N)
  XLA_PYTHON_CLIENT_PREALLOCATE=$p python3 -m difflight._cli fit data/demo_target.png --scene data/demo_guess.toml --out /tmp/fo/$p.json --force --quiet > /dev/null 2>&1
  t1=$(date +%s.%N)
  python3 -c "import json; d=json.load(open('/tmp/fo/$p.json')); t=d['time_s']; print('prealloc=$p', 'process %.2f s' % ($t1-$t0), 'fit total %.3f setup %.3f solve %.3f diagnostics %.3f' % (t['total'], t['setup'], t['solve'], t['diagnostics']), d['status'], d['iterations'])"
 done
done
