#!/usr/bin/env bash
# Call C (carry .snap): wait for the run's summary, bring back its small files, then the CUDA tests.
set -u
T0=$(date +%s); while [ $(( $(date +%s) - T0 )) -lt ${WAIT:-300} ]; do [ -f /root/runs/c5/summary.json ] && break; sleep 5; done
mkdir -p $OUT/run && for f in config.json metrics.jsonl events.jsonl summary.json; do cp /root/runs/c5/$f $OUT/run/ 2>/dev/null; done
cp /root/run.log /root/flags.txt $OUT/ 2>/dev/null
grep -o '"wall_s": [0-9.]*' /root/runs/c5/summary.json
if [ -z "${NO_TESTS:-}" ]; then
  python3 -m pip install -q --no-index --no-deps --target /root/dp/pytest_pkgs /root/dp/pytest_whl/*.whl > /dev/null 2>&1
  cd /root/snap && export PYTHONPATH=/root/dp/pkgs:/root/dp/site:/root/dp/pytest_pkgs:$PWD
  timeout ${TEST_S:-200} python -m pytest -p no:cacheprovider -q tests/test_reward_model.py tests/test_sac.py tests/test_replay.py -k "cuda" > $OUT/cuda_tests.log 2>&1; echo "tests rc $?"; tail -5 $OUT/cuda_tests.log
fi
