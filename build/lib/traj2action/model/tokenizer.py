"""Language tokenizers: the PaliGemma SentencePiece tokenizer read from a local directory, and a built-in
UTF-8 byte tokenizer for the small presets (nothing to train or download; saved with the checkpoint).

Both turn a list of task strings into ``(ids, mask)`` of shape (B, max_len) with the pi0 prompt format:
BOS, the cleaned task, then a newline; right-padded with id 0 and truncated to ``max_len``.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Protocol

import torch
from torch import Tensor

PAD_ID = 0
TOKENIZER_DIR = "tokenizer"


class Tokenizer(Protocol):
    vocab_size: int

    def encode(self, text: str) -> list[int]: ...

    def save(self, directory: Path) -> None: ...


def clean_task(text: str) -> str:
    """pi0's prompt cleaning: one line, underscores as spaces."""
    return text.strip().replace("_", " ").replace("\n", " ")


class ByteTokenizer:
    """UTF-8 bytes shifted by 2: 0 = pad, 1 = BOS, 2..257 = bytes. Never out of vocabulary."""

    vocab_size = 258
    BOS_ID = 1

    def encode(self, text: str) -> list[int]:
        return [self.BOS_ID] + [b + 2 for b in (clean_task(text) + "\n").encode("utf-8")]

    def save(self, directory: Path) -> None:
        directory.mkdir(parents=True, exist_ok=True)
        (directory / "tokenizer_config.json").write_text(json.dumps({"type": "bytes"}) + "\n")


class PaliGemmaTokenizer:
    """The Gemma SentencePiece vocabulary from ``<dir>/tokenizer.json`` (as shipped with PaliGemma)."""

    def __init__(self, directory: str | Path):
        from tokenizers import Tokenizer as HFTokenizer

        self.directory = Path(directory)
        path = self.directory / "tokenizer.json"
        if not path.is_file():
            raise FileNotFoundError(
                f"PaliGemma tokenizer: {path} not found (set tokenizer_path to its directory)"
            )
        self._tok = HFTokenizer.from_file(str(path))
        bos = self._tok.token_to_id("<bos>")
        if bos is None:
            raise ValueError(f"PaliGemma tokenizer {path} has no <bos> token")
        self.bos_id = bos
        self.vocab_size = self._tok.get_vocab_size()

    def _ids(self, text: str) -> list[int]:
        return self._tok.encode(text, add_special_tokens=False).ids

    def encode(self, text: str) -> list[int]:
        return [self.bos_id, *self._ids(clean_task(text)), *self._ids("\n")]

    def save(self, directory: Path) -> None:
        directory.mkdir(parents=True, exist_ok=True)
        for f in self.directory.iterdir():
            if f.is_file() and (f.name.startswith("tokenizer") or f.name == "special_tokens_map.json"):
                shutil.copy2(f, directory / f.name)


def build_tokenizer(kind: str, path: str | None) -> Tokenizer:
    if kind == "bytes":
        return ByteTokenizer()
    if kind == "paligemma":
        if path is None:
            raise ValueError("tokenizer=paligemma needs tokenizer_path=<directory with tokenizer.json>")
        return PaliGemmaTokenizer(path)
    raise ValueError(f"unknown tokenizer {kind!r}; known: bytes, paligemma")


def tokenize(tok: Tokenizer, texts: list[str], max_len: int) -> tuple[Tensor, Tensor]:
    """Tasks -> ids (B, max_len) long, mask (B, max_len) bool. Long prompts are cut at ``max_len``."""
    if isinstance(texts, str) or not all(isinstance(t, str) for t in texts):
        raise TypeError(f"task must be a list of str, got {type(texts).__name__}")
    ids = torch.full((len(texts), max_len), PAD_ID, dtype=torch.long)
    mask = torch.zeros(len(texts), max_len, dtype=torch.bool)
    for i, text in enumerate(texts):
        row = tok.encode(text)[:max_len]
        ids[i, : len(row)] = torch.tensor(row, dtype=torch.long)
        mask[i, : len(row)] = True
    return ids, mask
