"""A word-level tokenizer over a fixed vocabulary built from the task instructions.

No downloads: the vocabulary is the set of words in the training instructions,
stored in the checkpoint, so a policy reads exactly the words it was trained on
and maps anything else to ``<unk>``.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence

import torch

PAD, UNK = "<pad>", "<unk>"
_WORD = re.compile(r"[a-z0-9]+")


def words(text: str) -> list[str]:
    return _WORD.findall(text.lower())


def build_vocab(instructions: Iterable[str]) -> tuple[str, ...]:
    """Sorted vocabulary with the two special tokens first (ids 0 and 1)."""
    found = sorted({w for text in instructions for w in words(text)})
    return (PAD, UNK, *found)


class WordTokenizer:
    def __init__(self, vocab: Sequence[str], max_len: int):
        if len(vocab) < 2 or vocab[0] != PAD or vocab[1] != UNK:
            raise ValueError(f"vocabulary must start with {PAD!r}, {UNK!r}; got {list(vocab[:2])}")
        if max_len < 1:
            raise ValueError(f"max_len must be positive, got {max_len}")
        self.vocab = tuple(vocab)
        self.max_len = max_len
        self._ids = {w: i for i, w in enumerate(self.vocab)}

    def __len__(self) -> int:
        return len(self.vocab)

    def encode(self, text: str) -> list[int]:
        """Ids of the first ``max_len`` words, padded with ``<pad>`` (id 0)."""
        ids = [self._ids.get(w, 1) for w in words(text)][: self.max_len]
        return ids + [0] * (self.max_len - len(ids))

    def __call__(self, texts: Sequence[str]) -> torch.Tensor:
        if isinstance(texts, str):
            raise TypeError("expected a list of instructions, got a single string")
        return torch.tensor([self.encode(t) for t in texts], dtype=torch.long).reshape(
            len(texts), self.max_len
        )
