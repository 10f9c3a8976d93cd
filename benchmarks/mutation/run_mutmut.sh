#!/usr/bin/env bash
# Mutation testing of the scope in pyproject.toml's [tool.mutmut] (docs/testing.md).
#   nice -n 10 benchmarks/mutation/run_mutmut.sh            # mutate, test, summarise
# Resumable: mutmut keeps its results in mutants/; rerunning continues where it stopped.
# Needs mutmut (pip install mutmut); uses one test process (CPU-heavy: run it niced).
set -euo pipefail
cd "$(dirname "$0")/../.."
unset PYTHONPATH  # mutmut puts mutants/src first on sys.path itself
export CKIL_NO_PROGRESS=1 OMP_NUM_THREADS=1
mutmut run --max-children 1 >/dev/null 2>&1 || true
mutmut results --all true > mutants/results.txt 2>&1 || mutmut results > mutants/results.txt
python - <<'PY'
import collections
rows = [l.split(":") for l in open("mutants/results.txt") if ": " in l]
c = collections.Counter(r[-1].strip() for r in rows)
killed = c.get("killed", 0) + c.get("timeout", 0)
survived = c.get("survived", 0)
print(dict(c))
print(f"killed {killed} of {killed + survived} tested mutants: {100 * killed / max(killed + survived, 1):.1f}%")
PY
