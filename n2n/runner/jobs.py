"""What a launcher runs: a job, picklable, executed in-process, in a worker subprocess or on a
SLURM node. A sweep's jobs are its runs (``RunJob``); ``n2n tune``'s are its workers
(``n2n.runner.tune.worker.TuneWorker``), so both commands launch through one contract."""
from __future__ import annotations

import importlib
import json
import os
import sys
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable


@runtime_checkable
class Job(Protocol):
    """One unit a launcher runs (docs/plugins.md, "launcher"). ``execute`` returns a result
    ``{"run": run_name, "status": ..., "error": ...}`` and, for a run, never raises: one failed
    run must not end a sweep."""

    run_name: str
    out: str                        # the stage store every job of a launch shares

    @property
    def log(self) -> Path: ...      # where a worker process sends this job's output

    def load(self) -> Any: ...      # the experiment it trains (a launcher reads its trainer.devices)

    def execute(self, forced: set[str]) -> dict[str, Any]: ...

    def to_json(self) -> dict[str, Any]: ...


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

    @property
    def log(self) -> Path:
        return Path(self.out) / "runs" / f"{self.run_name}.log"

    def execute(self, forced: set[str]) -> dict[str, Any]:
        return execute_run(self, forced)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, raw: dict[str, Any]) -> RunJob:
        return cls(**raw)


def execute_job(job: Job, forced: set[str] | None = None) -> dict[str, Any]:
    """Run one job of any kind (a top-level function: submitit pickles it for its array)."""
    return job.execute(forced if forced is not None else set())


def execute_run(job: RunJob, forced: set[str] | None = None) -> dict[str, Any]:
    """Run one run; a failure is returned as data, never raised, so other runs go on."""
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
        job = load_job(Path(request["job"]))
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


def dump(job: Job, path: Path) -> Path:
    """``job`` as JSON, with its class, for a worker process (``load_job``)."""
    kind = type(job)
    path.write_text(json.dumps({"type": f"{kind.__module__}:{kind.__qualname__}", "job": job.to_json()}))
    return path


def load_job(path: Path) -> Job:
    """The job ``dump`` wrote: only n2n's own job classes, which a launcher of n2n writes."""
    raw = json.loads(path.read_text())
    module, _, name = raw["type"].partition(":")
    if module.split(".")[0] != "n2n":
        raise ValueError(f"{path}: not an n2n job class: {raw['type']}")
    return getattr(importlib.import_module(module), name).from_json(raw["job"])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
