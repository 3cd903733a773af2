"""Narration length against a text encoder's context: sentence splitting and CLIP token counts.

CLIP's tokenizer holds 77 tokens including its start and end tokens; a longer narration is cut
there. ``n2n data check`` counts how many narrations would be cut, and the text encoders use
``split_sentences`` for ``long_text: sentences`` (the mean of per-sentence embeddings).
"""
from __future__ import annotations

import os
import re
from functools import lru_cache
from typing import Iterable

LONG_TEXT = ("sentences", "truncate")
CLIP_TOKENIZER = "ViT-B-32"
_SENTENCE_END = re.compile(r"(?<=[.!?;])\s+")


def split_sentences(text: str | None) -> list[str]:
    """The sentences of ``text`` (split after . ! ? ; and whitespace); at least one (maybe empty)."""
    parts = [p.strip() for p in _SENTENCE_END.split(text or "")]
    return [p for p in parts if p] or [""]


@lru_cache(maxsize=4)
def clip_tokenizer(model: str = CLIP_TOKENIZER):
    """open_clip's tokenizer for ``model`` (its BPE vocabulary ships with open_clip: no download)."""
    os.environ.setdefault("HF_HUB_DISABLE_TELEMETRY", "1")
    import open_clip

    return open_clip.get_tokenizer(model)


def token_count(tokenizer, text: str | None) -> int:
    """Tokens ``text`` takes in CLIP's context: its BPE tokens plus the start and end tokens."""
    return len(tokenizer.encode(text or "")) + 2


def over_context(texts: Iterable[str | None], tokenizer=None, context: int | None = None) -> tuple[int, int, int]:
    """(narrations longer than the context, narrations counted, the longest in tokens)."""
    tokenizer = tokenizer or clip_tokenizer()
    limit = context or int(getattr(tokenizer, "context_length", 77))
    over = counted = longest = 0
    for t in texts:
        if t is None:
            continue
        n = token_count(tokenizer, t)
        counted += 1
        over += n > limit
        longest = max(longest, n)
    return over, counted, longest
