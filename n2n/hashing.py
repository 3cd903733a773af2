"""Content hashes, in one place: of JSON-able values (configs, cache identities) and of files.

Every hash is SHA-256, written as a hex prefix; values are hashed through one canonical JSON
form, so key order and tuple-vs-list never change a hash.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

CHUNK = 1 << 20


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def content_hash(obj: Any, length: int = 16) -> str:
    """The hash of a JSON-able value."""
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()[:length]


def update_with_file(h: "hashlib._Hash", path: Path) -> None:
    """Feed a file's name and bytes into ``h`` (a marker when it is missing)."""
    h.update(Path(path).name.encode())
    try:
        with open(path, "rb") as fh:
            while block := fh.read(CHUNK):
                h.update(block)
    except FileNotFoundError:
        h.update(b"<missing>")


def file_digest(path: str | Path, length: int = 16) -> str:
    """The hash of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(CHUNK):
            h.update(block)
    return h.hexdigest()[:length]


def file_record(path: str | Path) -> dict[str, Any]:
    """What a writer keeps of a file to check it on reuse: its size and SHA-256."""
    return {"size": Path(path).stat().st_size, "sha256": file_digest(path, 64)}


def file_record_problem(path: str | Path, record: Any) -> str | None:
    """Why the file at ``path`` does not match ``record`` (``file_record``'s), or None when it does."""
    if not isinstance(record, dict) or "sha256" not in record:
        return "no checksum record"
    size = Path(path).stat().st_size
    if size != record.get("size"):
        return f"has {size} bytes, recorded {record.get('size')}"
    if file_digest(path, 64) != record.get("sha256"):
        return "checksum differs from its record"
    return None


def damaged_artifacts(folder: Path, record: dict[str, Any]) -> list[str]:
    """Files of a stage ``folder`` whose size or SHA-256 no longer matches its stage record's
    ``artifacts`` (n2n.runner.pipeline.artifact_record writes them); empty: all intact."""
    bad = []
    for name, want in (record.get("artifacts") or {}).items():
        path = Path(folder) / name
        problem = "missing" if not path.is_file() else file_record_problem(path, want)
        if problem is not None:
            bad.append(f"{name} {problem.replace(' from its record', '')}")
    return bad
