"""Language tokenizers: the PaliGemma SentencePiece tokenizer read from a local directory, and two
built-in ones for the small from-scratch presets (nothing to train or download; saved with the checkpoint):
hashed words (one token a word, so a colour word is one embedding to ground) and UTF-8 bytes.

Both turn a list of task strings into ``(ids, mask)`` of shape (B, max_len) with the pi0 prompt format:
BOS, the cleaned task, then a newline; right-padded with id 0 and truncated to ``max_len``.
"""

from __future__ import annotations

import hashlib
import json
import re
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


class WordTokenizer:
    """Lower-cased words (runs of letters and digits) hashed into ``vocab_size - 3`` buckets: 0 = pad,
    1 = BOS, 2 = newline. A from-scratch model grounds a word as one embedding; with bytes it must first
    learn to compose "yellow" from six tokens, which 15 demos per colour did not teach (docs/results.md).
    The hash (BLAKE2b) is stable across machines and Python runs; ``collisions`` lists words sharing an id."""

    BOS_ID = 1
    NEWLINE_ID = 2
    SPECIAL = 3

    def __init__(self, vocab_size: int):
        if vocab_size <= self.SPECIAL:
            raise ValueError(f"tokenizer=words needs vocab_size > {self.SPECIAL}, got {vocab_size}")
        self.vocab_size = vocab_size

    def word_id(self, word: str) -> int:
        digest = hashlib.blake2b(word.encode("utf-8"), digest_size=8).digest()
        return self.SPECIAL + int.from_bytes(digest, "little") % (self.vocab_size - self.SPECIAL)

    def encode(self, text: str) -> list[int]:
        words = re.findall(r"[^\W_]+", clean_task(text).lower())
        return [self.BOS_ID, *(self.word_id(w) for w in words), self.NEWLINE_ID]

    def collisions(self, texts: list[str]) -> dict[int, list[str]]:
        """Ids shared by more than one distinct word of ``texts``."""
        by_id: dict[int, set[str]] = {}
        for text in texts:
            for w in re.findall(r"[^\W_]+", clean_task(text).lower()):
                by_id.setdefault(self.word_id(w), set()).add(w)
        return {i: sorted(ws) for i, ws in by_id.items() if len(ws) > 1}

    def save(self, directory: Path) -> None:
        directory.mkdir(parents=True, exist_ok=True)
        config = {"type": "words", "vocab_size": self.vocab_size}
        (directory / "tokenizer_config.json").write_text(json.dumps(config) + "\n")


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


def build_tokenizer(kind: str, path: str | None, vocab_size: int | None = None) -> Tokenizer:
    if kind == "bytes":
        return ByteTokenizer()
    if kind == "words":
        if vocab_size is None:
            raise ValueError("tokenizer=words needs vocab_size")
        return WordTokenizer(vocab_size)
    if kind == "paligemma":
        if path is None:
            raise ValueError("tokenizer=paligemma needs tokenizer_path=<directory with tokenizer.json>")
        return PaliGemmaTokenizer(path)
    raise ValueError(f"unknown tokenizer {kind!r}; known: words, bytes, paligemma")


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
