"""A run as a picklable job, executed in-process, in a worker subprocess or on a SLURM node."""
from __future__ import annotations

import json
import os
import sys
import traceback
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
        from n2n.policies.loading import load_experiment

        return load_experiment(self.experiment, [*self.overrides, f"seed={self.seed}"])


def execute_job(job: RunJob, forced: set[str] | None = None) -> dict[str, Any]:
    """Run one job; a failure is returned as data, never raised, so other runs go on."""
    from n2n.errors import UserError
    from n2n.runner.pipeline import RunOptions, run_experiment

    opts = RunOptions(out=Path(job.out), run_name=job.run_name, variant=job.variant, group=job.group,
                      tags=list(job.tags), force=job.force, forced=forced if forced is not None else set())
    try:
        record = run_experiment(job.load(), opts)
        return {"run": job.run_name, "status": record.status, "error": record.error}
    except UserError as exc:
        error = str(exc)
    except Exception as exc:  # noqa: BLE001 - any bug or OS error in one run must not end the sweep
        traceback.print_exc()
        error = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}".rstrip(": ")
    mark_failed(Path(job.out) / "runs" / job.run_name / "run.json", error)
    return {"run": job.run_name, "status": "failed", "error": error}


def mark_failed(record: Path, error: str) -> None:
    """A run record left saying ``running`` by a failure outside the stages now says ``failed``."""
    from n2n.io import atomic_write_json, read_json_or_none

    current = read_json_or_none(record)
    if current and current.get("status") == "running":
        atomic_write_json(record, {**current, "status": "failed", "error": error})


def serve() -> int:
    """``python -m n2n.runner.jobs --serve``: a worker of the local launcher that runs many jobs.

    Each stdin line is ``{"job": JOB.json, "log": LOG}``; the job's output goes to LOG and one JSON
    result line comes back on stdout. One interpreter serves every job of its slot, so torch,
    Lightning and the plugins are imported once, not once per run."""
    results = os.fdopen(os.dup(1), "w")
    saved_err = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)  # between jobs nothing may write into the result channel
    forced: set[str] = set()
    for line in sys.stdin:
        request = json.loads(line)
        job = RunJob(**json.loads(Path(request["job"]).read_text()))
        with open(request["log"], "w") as log:
            os.dup2(log.fileno(), 1)
            os.dup2(log.fileno(), 2)
            try:
                result = execute_job(job, forced)
            except Exception as exc:  # a bug in one run must not take the slot's other runs with it
                traceback.print_exc()
                result = {"run": job.run_name, "status": "failed", "error": f"{type(exc).__name__}: {exc}"}
            finally:
                sys.stdout.flush()
                sys.stderr.flush()
                os.dup2(devnull, 1)
                os.dup2(saved_err, 2)
        results.write(json.dumps({**result, "worker": os.getpid()}) + "\n")
        results.flush()
    return 0


def main(argv: list[str]) -> int:
    """``python -m n2n.runner.jobs --serve``: the local launcher's worker (see ``serve``)."""
    if argv != ["--serve"]:
        print("usage: python -m n2n.runner.jobs --serve", file=sys.stderr)
        return 2
    return serve()


def dump(job: RunJob, path: Path) -> Path:
    path.write_text(json.dumps(asdict(job)))
    return path


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
