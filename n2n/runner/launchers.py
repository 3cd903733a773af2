"""Launcher plugins: how a sweep's runs and ``n2n tune``'s workers are executed.

A launcher is built from ``{name, **params}`` (a sweep's ``launcher:`` section, or ``n2n tune
--launcher NAME --launcher-param K=V``) and has one method, ``launch(jobs)`` (``Launcher``): the
jobs are a sweep's runs or a study's workers (``n2n.runner.jobs.Job``), so a launcher plugin
serves both commands. ``local`` runs sequentially in this process on CPU, or one job per visible
GPU in parallel. ``submitit`` submits a SLURM job array (submitit's local executor when there is
no SLURM). Concurrent runs that need the same stage wait on its lock instead of training it twice.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any, Literal, Mapping, Sequence

from n2n import registry
from n2n.contracts import LauncherPlugin
from n2n.errors import UserError
from n2n.registry import register
from n2n.runner.jobs import Job, dump, execute_job


Launcher = LauncherPlugin   # the contract, stated once in n2n.contracts


DEFAULT_LAUNCHER = "local"  # a sweep file without `launcher:`, `n2n tune` without --launcher
LAUNCHER_HELP = "any registered launcher, a plugin's included (n2n registry list --kind launcher)"


def launcher_name(value: str) -> str:
    """argparse's ``type`` for ``--launcher`` of ``n2n sweep`` and ``n2n tune``: any registered
    launcher, a plugin's included. The registry is asked only when the option is given, so
    ``--help`` imports no plugin module; a wrong name is argparse's one line (exit 2)."""
    import argparse

    from n2n.errors import did_you_mean

    try:
        names = registry.names("launcher")
    except UserError as exc:  # a third-party plugin that fails to import
        raise argparse.ArgumentTypeError(str(exc)) from None
    if value not in names:
        raise argparse.ArgumentTypeError(f"unknown launcher '{value}'; {did_you_mean(value, names)}")
    return value


def build_launcher(settings: Mapping[str, Any]) -> Launcher:
    """The launcher ``{name, **params}`` describes (params already checked against its signature)."""
    launcher = registry.build("launcher", settings["name"], **{k: v for k, v in settings.items() if k != "name"})
    if not isinstance(launcher, Launcher):
        raise UserError(f"launcher {settings['name']}: {type(launcher).__qualname__} has no launch(jobs) method "
                        f"(docs/plugins.md, 'launcher')")
    return launcher


def visible_gpus() -> list[str]:
    """The GPUs this process may use, as ``CUDA_VISIBLE_DEVICES`` entries (indices or UUIDs).

    CUDA reads that list up to its first invalid entry, so ``-1`` (a common "no GPU") hides
    every device from there on; without the variable, every GPU torch counts."""
    env = os.environ.get("CUDA_VISIBLE_DEVICES")
    if env is not None:
        ids = []
        for d in (d.strip() for d in env.split(",")):
            if not d or (d.lstrip("-").isdigit() and int(d) < 0):
                break
            ids.append(d)
        return ids
    try:
        import torch

        return [str(i) for i in range(torch.cuda.device_count())]
    except Exception:
        return []


def cpu_share(workers: int) -> dict[str, str]:
    """Thread limits giving each of ``workers`` processes its share of this machine's cores."""
    threads = str(max(1, (os.cpu_count() or 1) // workers))
    return {"OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads}


def requested_devices(trainer: dict[str, Any]) -> int:
    """How many devices a run's ``trainer.devices`` names explicitly (``auto``/-1: what it sees, 1)."""
    devices = trainer.get("devices", 1)
    if isinstance(devices, (list, tuple)):
        return len(devices)
    if isinstance(devices, str):
        parts = [d for d in devices.split(",") if d.strip()]
        return len(parts) if len(parts) > 1 else (int(parts[0]) if parts and parts[0].strip().isdigit() else 1)
    return int(devices) if isinstance(devices, int) and devices > 1 else 1


def refuse_multi_device_runs(jobs: Sequence[Job], gpus: int) -> None:
    """A local GPU worker sees one GPU, and Lightning's DDP launcher cannot re-run a worker: a
    run asking for several devices would fail in every worker, so the sweep stops first."""
    multi = [f"{job.run_name} ({n})" for job in jobs if (n := requested_devices(job.load().cfg["trainer"])) > 1]
    if multi:
        raise UserError(f"launcher local: {', '.join(multi[:3])}{' ...' if len(multi) > 3 else ''} ask(s) for "
                        f"several trainer.devices, but each local worker gets one of the {gpus} visible GPUs; add "
                        f"trainer.devices=1 to the sweep's overrides (one run per GPU), or train a DDP run with "
                        f"`n2n run` or the submitit launcher")


def local_slots(parallel: int | None) -> list[dict[str, str]]:
    """The environment of each parallel worker: one per visible GPU (``parallel`` caps it), each
    with its share of the CPU cores, or on CPU ``parallel`` workers with cores/parallel threads
    each. One slot: run in this process."""
    gpus = visible_gpus()
    if gpus:
        slots = min(len(gpus), parallel or len(gpus))
        return [{"CUDA_VISIBLE_DEVICES": g, **cpu_share(slots)} for g in gpus[:slots]]
    if (parallel or 1) > 1:
        return [cpu_share(parallel) for _ in range(parallel)]
    return [{}]


@register("launcher", "local")
class LocalLauncher:
    """With GPUs, one worker process per GPU (``parallel`` caps it). On CPU, sequential in-process,
    or ``parallel`` worker processes sharing the cores (each gets cores/parallel threads: small
    models use one core poorly, so two runs at a time finish a sweep sooner)."""

    def __init__(self, parallel: int | None = None):
        self.parallel = parallel

    @property
    def slots(self) -> int:
        """Jobs at once: one per visible GPU (``parallel`` caps it), else ``parallel`` (or 1)."""
        return len(local_slots(self.parallel))

    def launch(self, jobs: Sequence[Job]) -> list[dict[str, Any]]:
        slots = local_slots(self.parallel)
        if len(slots) > 1:
            if "CUDA_VISIBLE_DEVICES" in slots[0]:  # one GPU a worker; the CPU cores (data loading) shared
                refuse_multi_device_runs(jobs, len(visible_gpus()))
            return self._parallel(list(jobs), slots)
        forced: set[str] = set()
        return [execute_job(job, forced) for job in jobs]

    def _parallel(self, jobs: list[Job], slots: list[dict[str, str]]) -> list[dict[str, Any]]:
        """One persistent worker process per slot (``n2n.runner.jobs --serve``), each taking the next
        pending job; every job's output goes to its log (a run's: ``runs/<run>.log``) and progress
        lines come here."""
        import threading
        import time

        results: dict[int, dict[str, Any]] = {}
        pending = list(enumerate(jobs))
        lock = threading.Lock()
        tmp = Path(tempfile.mkdtemp(prefix="n2n-jobs-"))
        t0 = time.monotonic()

        def work(slot_env: dict[str, str]) -> None:
            proc: subprocess.Popen | None = None
            while True:
                with lock:
                    if not pending:
                        break
                    i, job = pending.pop(0)
                if proc is None or proc.poll() is not None:   # first run of the slot, or its worker died
                    proc = subprocess.Popen([sys.executable, "-m", "n2n.runner.jobs", "--serve"],
                                            env={**os.environ, **slot_env}, stdin=subprocess.PIPE,
                                            stdout=subprocess.PIPE, text=True)
                log = job.log  # a file, not a pipe: it never fills up
                log.parent.mkdir(parents=True, exist_ok=True)
                print(f"started {job.run_name} (log: {log})", flush=True)
                started = time.monotonic()
                try:
                    proc.stdin.write(json.dumps({"job": str(dump(job, tmp / f"job{i}.json")), "log": str(log)}) + "\n")
                    proc.stdin.flush()
                    line = proc.stdout.readline()
                except OSError:
                    line = ""
                try:
                    result = json.loads(line)
                except ValueError:
                    result = {"run": job.run_name, "status": "failed",
                              "error": f"worker exited with code {proc.wait()} (see {log})"}
                with lock:
                    results[i] = result
                    print(f"[{len(results)}/{len(jobs)}] {job.run_name} {result['status']} in "
                          f"{time.monotonic() - started:.0f} s ({time.monotonic() - t0:.0f} s elapsed)", flush=True)
            if proc is not None and proc.poll() is None:
                proc.stdin.close()
                proc.wait()

        threads = [threading.Thread(target=work, args=(env,), daemon=True) for env in slots]
        for thread in threads:
            thread.start()
        for thread in threads:
            while thread.is_alive():  # join with a timeout, so Ctrl-C reaches this thread
                thread.join(0.5)
        shutil.rmtree(tmp, ignore_errors=True)
        return [results[i] for i in range(len(jobs))]


@register("launcher", "submitit")
class SubmititLauncher:
    """SLURM job arrays through submitit; partition, time and GPUs per job come from the sweep file."""

    def __init__(self, folder: str = "submitit", partition: str | None = None, timeout_min: int = 240,
                 gpus_per_node: int = 1, tasks_per_node: int = 1, cpus_per_task: int = 8, mem_gb: int | None = None,
                 array_parallelism: int = 64, cluster: Literal["slurm", "local", "debug"] | None = None, additional: dict | None = None):
        self.folder, self.cluster = folder, cluster
        self.params = {"timeout_min": timeout_min, "gpus_per_node": gpus_per_node, "tasks_per_node": tasks_per_node,
                       "cpus_per_task": cpus_per_task, "slurm_array_parallelism": array_parallelism}
        if partition:
            self.params["slurm_partition"] = partition
        if mem_gb:
            self.params["mem_gb"] = mem_gb
        if additional:
            self.params["slurm_additional_parameters"] = dict(additional)

    def executor(self, out: Path):
        import submitit

        ex = submitit.AutoExecutor(folder=str(out / self.folder), cluster=self.cluster)
        # submitit ignores parameters the local executor does not know, with a warning per key
        params = self.params if ex.cluster == "slurm" else {"timeout_min": self.params["timeout_min"]}
        ex.update_parameters(**params)
        return ex

    def launch(self, jobs: Sequence[Job]) -> list[dict[str, Any]]:
        if not jobs:
            return []
        try:
            ex = self.executor(Path(jobs[0].out))
        except ModuleNotFoundError:
            raise UserError("launcher submitit: the submitit package is not installed (pip install submitit)") from None
        handles = ex.map_array(execute_job, list(jobs))
        results = []
        for job, handle in zip(jobs, handles):
            try:
                results.append(handle.result())
            except Exception as exc:  # a job killed by SLURM, or a crash in the worker
                lines = str(exc).strip().splitlines()
                results.append({"run": job.run_name, "status": "failed",
                                "error": (lines[-1] if lines else type(exc).__name__)[:300]})
        return results
