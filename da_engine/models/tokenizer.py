"""A byte-level tokenizer for the random-init presets (tests and benchmarks only).

Random text towers have no trained vocabulary, and nothing may be downloaded, so the presets use a
real `transformers` fast tokenizer whose vocabulary is just the 256 byte symbols plus three special
tokens. Every string tokenizes without unknowns, the tokenizer saves and reloads through
`AutoTokenizer` like any checkpoint's, and it carries no meaning; real checkpoints always use the
tokenizer shipped in their own directory.
"""

from __future__ import annotations

from tokenizers import Tokenizer, decoders, models, normalizers, pre_tokenizers, processors
from transformers import PreTrainedTokenizerFast

BOS_TOKEN, EOS_TOKEN, PAD_TOKEN = "<|startoftext|>", "<|endoftext|>", "<pad>"
NUM_BYTE_TOKENS = 256
BOS_ID, EOS_ID, PAD_ID = NUM_BYTE_TOKENS, NUM_BYTE_TOKENS + 1, NUM_BYTE_TOKENS + 2
VOCAB_SIZE = NUM_BYTE_TOKENS + 3


def byte_level_tokenizer(max_length: int) -> PreTrainedTokenizerFast:
    """Lower-cased byte tokens wrapped as `<bos> ... <eos>`, truncated to `max_length` tokens."""
    vocab = {symbol: index for index, symbol in enumerate(sorted(pre_tokenizers.ByteLevel.alphabet()))}
    vocab.update({BOS_TOKEN: BOS_ID, EOS_TOKEN: EOS_ID, PAD_TOKEN: PAD_ID})
    core = Tokenizer(models.BPE(vocab=vocab, merges=[]))
    core.normalizer = normalizers.Lowercase()
    core.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)
    core.decoder = decoders.ByteLevel()
    core.post_processor = processors.TemplateProcessing(
        single=f"{BOS_TOKEN} $A {EOS_TOKEN}", special_tokens=[(BOS_TOKEN, BOS_ID), (EOS_TOKEN, EOS_ID)]
    )
    return PreTrainedTokenizerFast(
        tokenizer_object=core,
        bos_token=BOS_TOKEN,
        eos_token=EOS_TOKEN,
        pad_token=PAD_TOKEN,
        model_max_length=max_length,
    )
