"""``n2n tune``: hyper-parameter search with Optuna, each trial an ordinary n2n run in the stage store.
This module is the study: its spec, storage, samplers and pruners, budget and recovery
(``worker`` runs the trials).

The study lives in a database (SQLite at ``DIR/study.db`` by default), so it survives a kill and is
shared by every worker: ``n2n tune`` processes, local worker processes or SLURM array tasks on the
same storage take trials from one global budget. A worker takes a trial under a file lock in
``DIR`` (the stage store every worker shares anyway), so the budget is exact and no trial runs
twice. A trial whose process died (same host: its pid is gone; any host on an RDB storage: its
heartbeat stopped) is marked failed and queued again with the same parameters.
"""
from __future__ import annotations

import contextlib
import os
import socket
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from n2n.errors import UserError
from n2n.io import file_lock
from n2n.runner.tune.space import Param, check_space

SAMPLERS = ("tpe", "random")
PRUNERS = ("median", "hyperband", "none")
DIRECTIONS = ("minimize", "maximize")
MAX_RETRIES = 2          # an interrupted trial is queued again at most this often
HEARTBEAT_S, GRACE_S = 60, 180  # RDB storages: a trial silent for GRACE_S is taken as dead


@dataclass
class TuneSpec:
    """Everything a worker needs (picklable, so it travels to a subprocess or a SLURM task)."""

    experiment: str                  # absolute path of EXP
    overrides: list[str]
    space: list[Param]
    trials: int
    out: str                         # absolute path of the stage store DIR
    storage: str                     # an RDB URL or journal:PATH
    study: str
    metric: str = "val/ade"
    direction: str = "minimize"
    sampler: str = "tpe"
    pruner: str = "median"
    seed: int = 0
    group: str | None = None         # wandb group (a sweep's name)
    tags: list[str] = field(default_factory=list)

    @property
    def final_epochs(self) -> int:
        from n2n.policies.loading import load_experiment

        exp = load_experiment(self.experiment, self.overrides)
        return int(exp.cfg[exp.policy.final_stage]["epochs"])


class TrialFailed(RuntimeError):
    """A trial's run failed; Optuna records it as failed and the study goes on."""


def one_line(exc: BaseException | str) -> str:
    text = str(exc).strip()
    return (text.splitlines()[0] if text else type(exc).__name__)[:300]


# ------------------------------------------------------------------ storage and study
def storage_url(out: Path, storage: str | None) -> str:
    if not storage:
        return f"sqlite:///{(out / 'study.db').resolve()}"
    if "://" not in storage and not storage.startswith("journal:"):
        return f"journal:{Path(storage).resolve()}"  # a plain path: Optuna's journal file
    return storage


def _shown(url: str) -> str:
    """The URL without its password, for messages."""
    try:
        from sqlalchemy.engine import make_url

        return make_url(url).render_as_string(hide_password=True)
    except Exception:
        return url.split("@")[-1] if "@" in url else url


def _mark_stale(study: Any, trial: Any) -> None:
    """Optuna's heartbeat found a trial silent for GRACE_S: it is retried like any interrupted one."""
    study._storage.set_trial_user_attr(trial._trial_id, "interrupted", f"no heartbeat for {GRACE_S} s")


def open_storage(url: str) -> Any:
    """Optuna storage for ``url``; one line (exit 2) when it cannot be opened."""
    import optuna

    try:
        if url.startswith("journal:"):
            from optuna.storages.journal import JournalFileBackend, JournalStorage

            path = Path(url.removeprefix("journal:"))
            if not path.parent.is_dir():
                raise FileNotFoundError(f"folder {path.parent} does not exist")
            return JournalStorage(JournalFileBackend(str(path)))
        kwargs: dict[str, Any] = {}
        if url.startswith("sqlite"):
            # several workers write one SQLite file: wait for its lock instead of failing at once
            kwargs = {"connect_args": {"timeout": 60}}
            sqlite_path = url.split("///", 1)[-1]
            if sqlite_path and not Path(sqlite_path).parent.is_dir():
                raise FileNotFoundError(f"folder {Path(sqlite_path).parent} does not exist")
        with warnings.catch_warnings():  # heartbeats are "experimental" in Optuna: no warning per worker
            warnings.simplefilter("ignore")
            return optuna.storages.RDBStorage(url, engine_kwargs=kwargs, heartbeat_interval=HEARTBEAT_S,
                                              grace_period=GRACE_S, heartbeat_stale_trial_callback=_mark_stale)
    except Exception as exc:  # sqlalchemy's many kinds: bad scheme, missing driver, refused connection
        raise UserError(f"--storage: cannot open '{_shown(url)}': {type(exc).__name__}: {one_line(exc)} "
                        f"(valid: sqlite:///FILE, postgresql://..., mysql://..., journal:FILE)") from None


def study_settings(spec: TuneSpec) -> dict[str, Any]:
    """What a study is: resuming it with a different experiment, space or metric is a mistake."""
    return {"experiment": spec.experiment, "overrides": list(spec.overrides), "metric": spec.metric,
            "space": [asdict(p) | {"choices": list(p.choices)} for p in spec.space]}


def lock_path(spec: TuneSpec) -> Path:
    """Taken to create the study and to take each trial: in DIR, the store every worker shares."""
    return Path(spec.out) / f".tune-{spec.study}.lock"


def prepare(spec: TuneSpec) -> Any:
    """Check everything a trial needs, then create (or load) the study; no trial starts here."""
    import optuna

    if spec.trials < 1:
        raise UserError(f"--trials: expected at least 1, got {spec.trials}")
    check_space(spec.space, spec.experiment, spec.overrides, "--space")
    optuna.logging.set_verbosity(optuna.logging.ERROR)  # n2n prints one line per trial
    with file_lock(lock_path(spec)):  # two `n2n tune` starting at once must not both create the tables
        storage = open_storage(spec.storage)
        try:
            study = optuna.create_study(storage=storage, study_name=spec.study, direction=spec.direction,
                                        load_if_exists=True)
        except Exception as exc:
            raise UserError(f"--storage: cannot use '{_shown(spec.storage)}': {type(exc).__name__}: "
                            f"{one_line(exc)}") from None
        if study.direction.name.lower() != spec.direction:
            raise UserError(f"study '{spec.study}' in {_shown(spec.storage)} was created to {study.direction.name.lower()}; "
                            f"give --direction {study.direction.name.lower()} or a new --study name")
        settings = study_settings(spec)
        known = study.user_attrs.get("settings")
        if known is None:
            study.set_user_attr("settings", settings)
        elif known != settings:
            differs = ", ".join(k for k in settings if settings[k] != known.get(k))
            raise UserError(f"study '{spec.study}' in {_shown(spec.storage)} was started with a different {differs}; "
                            f"resume it with the same arguments or give a new --study name")
    return study


def load(spec: TuneSpec) -> Any:
    import optuna

    optuna.logging.set_verbosity(optuna.logging.ERROR)  # n2n prints one line per trial
    return optuna.load_study(study_name=spec.study, storage=open_storage(spec.storage))


# ------------------------------------------------------------------ samplers, pruners, budget
def make_sampler(name: str, seed: int) -> Any:
    import optuna

    if name == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    # constant liar: workers running in parallel do not all sample next to the same best point
    return optuna.samplers.TPESampler(seed=seed, constant_liar=True)


def make_pruner(name: str, max_epochs: int | None) -> Any:
    """``max_epochs`` None: Hyperband takes the epochs of the first finished trial."""
    import optuna

    if name == "median":  # after 2 finished trials, from the second validation on
        return optuna.pruners.MedianPruner(n_startup_trials=2, n_warmup_steps=2)
    if name == "hyperband":
        return optuna.pruners.HyperbandPruner(min_resource=1, reduction_factor=3,
                                              max_resource="auto" if max_epochs is None else max(1, max_epochs))
    return optuna.pruners.NopPruner()


def budget_used(trials: list[Any]) -> int:
    """Trials that count against ``--trials``: all of them, except interrupted ones queued again
    (their retry counts instead)."""
    retried = {t.user_attrs.get("retry_of") for t in trials} - {None}
    return sum(1 for t in trials if t.number not in retried)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _retries(trial: Any, by_number: dict[int, Any]) -> int:
    n, t = 0, trial
    while t.user_attrs.get("retry_of") is not None and t.user_attrs["retry_of"] in by_number:
        n, t = n + 1, by_number[t.user_attrs["retry_of"]]
    return n


def recover_interrupted(study: Any) -> list[int]:
    """Fail the trials whose process is gone and queue each again with its parameters (once per
    interruption, at most MAX_RETRIES times). Returns the numbers queued again."""
    import optuna
    from optuna.trial import TrialState

    storage = study._storage
    if isinstance(storage, optuna.storages.RDBStorage):
        with contextlib.suppress(Exception):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                optuna.storages.fail_stale_trials(study)
    host = socket.gethostname()
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        owner = t.user_attrs.get("owner")
        if owner is None:  # a worker records itself before it lets go of the lock we hold: it died first
            reason = "its worker ended before it started the trial"
        elif owner.get("host") == host and not _alive(int(owner.get("pid", 0))):
            reason = f"its process {owner['pid']} ended mid-trial"
        else:
            continue
        storage.set_trial_user_attr(t._trial_id, "interrupted", reason)
        storage.set_trial_state_values(t._trial_id, state=TrialState.FAIL)
    trials = study.get_trials(deepcopy=False)
    by_number = {t.number: t for t in trials}
    retried = {t.user_attrs.get("retry_of") for t in trials}
    queued = []
    for t in trials:
        if (t.state == TrialState.FAIL and t.user_attrs.get("interrupted") and t.number not in retried
                and _retries(t, by_number) < MAX_RETRIES):
            study.enqueue_trial(t.params, user_attrs={"retry_of": t.number})
            queued.append(t.number)
    return queued
