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


def damaged_artifacts(folder: Path, record: dict[str, Any]) -> list[str]:
    """Files of a stage ``folder`` whose size or SHA-256 no longer matches its stage record's
    ``artifacts`` (n2n.runner.pipeline.artifact_record writes them); empty: all intact."""
    bad = []
    for name, want in (record.get("artifacts") or {}).items():
        path = Path(folder) / name
        if not path.is_file():
            bad.append(f"{name} missing")
        elif path.stat().st_size != want.get("size"):
            bad.append(f"{name} has {path.stat().st_size} bytes, recorded {want.get('size')}")
        elif file_digest(path, 64) != want.get("sha256"):
            bad.append(f"{name} checksum differs")
    return bad
