"""A run as a picklable job, executed in-process, in a worker subprocess or on a SLURM node."""
from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any


@dataclass
class RunJob:
    run_name: str
    variant: str
    seed: int
    experiment: str | None          # experiment file (absolute path)
    overrides: list[str]
    out: str
    group: str | None = None
    tags: list[str] = field(default_factory=list)
    force: bool = False

    def load(self):
        from n2n.config import load_experiment

        return load_experiment(self.experiment, [*self.overrides, f"seed={self.seed}"])


def execute_job(job: RunJob, forced: set[str] | None = None) -> dict[str, Any]:
    """Run one job; a failure is returned as data, never raised, so other runs go on."""
    from n2n.errors import UserError
    from n2n.runner.pipeline import RunOptions, run_experiment

    opts = RunOptions(out=Path(job.out), run_name=job.run_name, variant=job.variant, group=job.group,
                      tags=list(job.tags), force=job.force, forced=forced if forced is not None else set())
    try:
        record = run_experiment(job.load().cfg, opts)
        return {"run": job.run_name, "status": record.status, "error": record.error}
    except UserError as exc:
        return {"run": job.run_name, "status": "failed", "error": str(exc)}


def main(argv: list[str]) -> int:
    """``python -m n2n.runner.jobs JOB.json``: the per-GPU worker of the local launcher."""
    job = RunJob(**json.loads(Path(argv[0]).read_text()))
    result = execute_job(job)
    print(json.dumps(result), flush=True)
    return 0 if result["status"] == "done" else 1


def dump(job: RunJob, path: Path) -> Path:
    path.write_text(json.dumps(asdict(job)))
    return path


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
