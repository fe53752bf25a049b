"""Pack a pipeline run directory's JSON outputs into one file beside it (device_run.sh: at most
8 files come back from the device machine).

    python benchmarks/_pack_run.py RUN_DIR   ->   RUN_DIR.json: {"results": ..., "validation": ...,
                                                  "metrics": [every metrics.jsonl line]}
"""

import json
import sys
from pathlib import Path


def pack(run: Path) -> dict:
    """Every non-empty *.json of the run by name (an empty one, a step that timed out before
    writing, e.g. retrieval.json, is listed under "empty"), and metrics.jsonl's lines."""
    files = sorted(run.glob("*.json"))
    out = {f.stem: json.loads(f.read_text()) for f in files if f.read_text().strip()}
    out["empty"] = [f.name for f in files if not f.read_text().strip()]
    metrics = run / "metrics.jsonl"
    out["metrics"] = [json.loads(x) for x in metrics.read_text().splitlines() if x.strip()] if metrics.exists() else []
    return out


if __name__ == "__main__":
    run = Path(sys.argv[1])
    if not run.is_dir():
        sys.exit(f"error: {run} is not a run directory")
    Path(f"{run}.json").write_text(json.dumps(pack(run)))
