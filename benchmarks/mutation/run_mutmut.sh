#!/usr/bin/env bash
# Mutation testing of the scope in pyproject's [tool.mutmut] and benchmarks/mutation/scope.py
# (docs/testing.md):
#   nice -n 12 benchmarks/mutation/run_mutmut.sh                              # whole scope
#   nice -n 12 benchmarks/mutation/run_mutmut.sh src/ckil/algorithms/bc.py    # some files
# Resumable: mutmut keeps its verdicts in mutants/; rerunning continues where it stopped.
# Needs mutmut (pip install -e ".[mutation]"); uses one test process (CPU-heavy: run it niced).
set -euo pipefail
cd "$(dirname "$0")/../.."
unset PYTHONPATH  # mutmut puts mutants/src first on sys.path itself
export CKIL_NO_PROGRESS=1 OMP_NUM_THREADS=1
python benchmarks/mutation/scope.py run "$@"
python benchmarks/mutation/scope.py summary | tee mutants/summary.txt
