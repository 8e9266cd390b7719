"""Tokenizers: the byte tokenizer's ids, the PaliGemma tokenizer read from a local directory (a tiny
tokenizer.json built here), and both travelling inside checkpoints."""

from __future__ import annotations

import shutil

import pytest
import torch
from tokenizers import Tokenizer, models, pre_tokenizers

from traj2action.config import override
from traj2action.model import MODEL_PRESETS, build_policy, load_pretrained, save_pretrained, unit_stats
from traj2action.model.tokenizer import (
    ByteTokenizer,
    PaliGemmaTokenizer,
    WordTokenizer,
    build_tokenizer,
    tokenize,
)

WORDS = ["<pad>", "<eos>", "<bos>", "<unk>", "pick", "up", "the", "water", "bottle", "\n"]


@pytest.fixture
def paligemma_dir(tmp_path):
    root = tmp_path / "paligemma"
    root.mkdir()
    tok = Tokenizer(models.WordLevel({w: i for i, w in enumerate(WORDS)}, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Split(" ", behavior="removed")
    tok.save(str(root / "tokenizer.json"))
    return root


def test_byte_tokenizer_ids_are_bos_then_shifted_utf8_then_newline():
    assert ByteTokenizer().encode("ab") == [1, 99, 100, 12]
    assert ByteTokenizer().encode(" pick_up\n") == [1, *[b + 2 for b in b"pick up"], 12]
    assert ByteTokenizer().encode("é") == [1, 0xC3 + 2, 0xA9 + 2, 12]


def test_tokenize_pads_masks_and_truncates():
    ids, mask = tokenize(ByteTokenizer(), ["ab", "abcdef"], max_len=5)
    assert ids.tolist() == [[1, 99, 100, 12, 0], [1, 99, 100, 101, 102]]
    assert mask.tolist() == [[True] * 4 + [False], [True] * 5]
    with pytest.raises(TypeError, match="list of str"):
        tokenize(ByteTokenizer(), "ab", max_len=5)


def test_paligemma_tokenizer_from_a_local_directory(paligemma_dir):
    tok = PaliGemmaTokenizer(paligemma_dir)
    assert tok.encode("pick up the water_bottle") == [2, 4, 5, 6, 7, 8, 9]
    assert tok.encode("pick up the unknownword") == [2, 4, 5, 6, 3, 9]
    with pytest.raises(FileNotFoundError, match=r"tokenizer\.json"):
        PaliGemmaTokenizer(paligemma_dir / "missing")
    with pytest.raises(ValueError, match="tokenizer_path"):
        build_tokenizer("paligemma", None)
    with pytest.raises(ValueError, match="unknown tokenizer"):
        build_tokenizer("sentencepiece", None)


def test_word_tokenizer_gives_each_word_one_stable_id():
    tok = WordTokenizer(1024)
    ids = tok.encode("Pick up the tomato and put it in the yellow_tray!")
    assert ids[0] == 1 and ids[-1] == 2 and len(ids) == 13  # BOS, eleven words, newline
    assert ids == tok.encode("pick up the tomato and put it in the yellow tray")  # case, _ and ! ignored
    assert ids[1:-1] == [
        tok.word_id(w)
        for w in ["pick", "up", "the", "tomato", "and", "put", "it", "in", "the", "yellow", "tray"]
    ]
    assert tok.word_id("yellow") == 326 and tok.word_id("blue") == 345  # golden: same on every machine
    assert all(3 <= i < 1024 for i in ids[1:-1])
    assert tok.collisions(["a b", "c"]) == {} and WordTokenizer(4).collisions(["a b"]) == {3: ["a", "b"]}
    with pytest.raises(ValueError, match="vocab_size"):
        WordTokenizer(3)


def test_the_simulated_tasks_words_never_share_an_id():
    """Every word of every simulated prompt (both splits) has its own id in the small presets' vocabulary."""
    from traj2action.sim import eval_configs
    from traj2action.sim.tasks import get_task

    texts = {get_task(t).text(c) for t in ("pwb", "ptt", "srp", "spc") for c in eval_configs(t)}
    assert len(texts) == 5
    assert WordTokenizer(1024).collisions(sorted(texts)) == {}


@pytest.mark.parametrize("kind", ["bytes", "words", "paligemma"])
def test_the_tokenizer_travels_inside_the_checkpoint(kind, paligemma_dir, tmp_path):
    extra = {
        "paligemma": [f"tokenizer={kind}", f"tokenizer_path={paligemma_dir}"],
        "words": ["tokenizer=words", "vocab_size=512"],
    }.get(kind, [])
    cfg = override(MODEL_PRESETS["tiny"], extra)
    policy = build_policy(cfg, unit_stats(cfg))
    want = tokenize(policy.tokenizer, ["pick up the water bottle"], cfg.max_token_len)[0]
    save_pretrained(policy, tmp_path / "ckpt")
    if kind == "paligemma":
        shutil.rmtree(paligemma_dir)  # the checkpoint must not need the original directory
    loaded = load_pretrained(tmp_path / "ckpt")
    got = tokenize(loaded.tokenizer, ["pick up the water bottle"], cfg.max_token_len)[0]
    assert torch.equal(got, want)


@pytest.mark.parametrize("preset", ["small", "small-state"])
def test_the_small_presets_give_every_simulated_prompt_its_own_ids_untruncated(preset):
    """The simulation's prompts (both PTT trays) fit the small presets' token budget, and no two of their
    words share a hashed id (a colour word collided with another word could not be grounded)."""
    from traj2action.sim.tasks import TASK_IDS, get_task

    cfg = MODEL_PRESETS[preset]
    tokenizer = build_tokenizer(cfg.tokenizer, cfg.tokenizer_path, cfg.vocab_size)
    prompts = {get_task(t).text(c) for t in TASK_IDS for c in get_task(t).eval_configs("val")}
    assert {"yellow", "blue"} <= {w for p in prompts for w in p.split()}
    assert max(len(tokenizer.encode(p)) for p in prompts) <= cfg.max_token_len
    assert tokenizer.collisions(sorted(prompts)) == {}
