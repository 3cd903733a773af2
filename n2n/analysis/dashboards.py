"""`n2n compare --wandb`: Table 1 as a wandb Table (and the closed loop's, ``closed_loop``, when the
sweep has `n2n sim` results), the report's plots and attention figure as images, and the report
folder as an artifact.

Offline unless an API key is configured (the wandb logger's ``auto`` mode), so it works on a
machine without network; `wandb sync` uploads the run later.
"""
from __future__ import annotations

import csv
import io
from pathlib import Path

from n2n.analysis.closed_loop_table import closed_loop_rows
from n2n.analysis.compare import CompareResult, table_csv
from n2n.wandb_mode import resolve_wandb_mode


def log_compare(res: CompareResult, project: str = "n2n") -> Path:
    """Log ``res`` to a wandb run of job type ``compare``; returns the run's local folder."""
    import wandb

    rows = list(csv.reader(io.StringIO(table_csv(res.table))))
    run = wandb.init(project=project, job_type="compare", dir=str(res.out), mode=resolve_wandb_mode("auto"),
                     config={"variants": list(res.table.variants), "scenarios": list(res.table.scenarios)})
    try:
        images = {f"report/{Path(p).stem}": wandb.Image(str(p)) for name, p in res.files.items()
                  if name.endswith(".png") and Path(p).is_file()}
        run.log({"table1": wandb.Table(columns=rows[0], data=[_cells(r) for r in rows[1:]]), **images})
        if res.sim is not None:   # the closed loop: a row per (variant, scenario), every metric's interval
            cols, sim_rows = closed_loop_rows(res.sim)
            run.log({"closed_loop": wandb.Table(columns=cols, data=sim_rows)})
        artifact = wandb.Artifact("compare-report", type="report")
        for path in res.files.values():
            if Path(path).is_file():
                artifact.add_file(str(path))
        run.log_artifact(artifact)
        return Path(run.dir).parent
    finally:
        run.finish()


def _cells(row: list[str]) -> list[object]:
    """CSV text back to numbers where it holds numbers (wandb sorts and plots those)."""
    out: list[object] = []
    for cell in row:
        try:
            out.append(float(cell) if cell else None)
        except ValueError:
            out.append(cell)
    return out
