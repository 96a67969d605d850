"""The 4-bit integers of a llama GGUF's Q4_1 linear weights, read from the file itself, by the Hugging
Face module names transformers loads them under.

A Q4_1 block is 20 bytes for 32 weights: an fp16 scale ``d``, an fp16 minimum ``m``, then 16 bytes of
4-bit values ``q`` (element i in the low nibble of byte i, element i + 16 in its high nibble), and
``w = d * q + m``. Reading the integers (instead of re-quantizing the dequantized fp32 weights) keeps
the packed decode path on exactly the values the file holds.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from gguf import GGMLQuantizationType, GGUFReader
from safetensors.torch import load_file, save_file

from model.data.atomic import staging_dir
from model.lm.packed import Int4Groups

_Q4_1_BLOCK_BYTES = 20  # fp16 d, fp16 m, 16 bytes of nibbles

# GGUF tensor name (inside blk.N) -> Hugging Face module (inside model.layers.N), for llama.
_LLAMA_LINEARS = {
    "attn_q": "self_attn.q_proj",
    "attn_k": "self_attn.k_proj",
    "attn_v": "self_attn.v_proj",
    "attn_output": "self_attn.o_proj",
    "ffn_gate": "mlp.gate_proj",
    "ffn_up": "mlp.up_proj",
    "ffn_down": "mlp.down_proj",
}


def q4_1_linears(path: Path, cache_file: Path, num_heads: int, num_kv_heads: int) -> dict[str, Int4Groups]:
    """HF module name (``model.layers.0.self_attn.q_proj``) -> the file's 4-bit groups, for every Q4_1
    decoder-layer linear of the llama GGUF at ``path``; tensors of other types are left out.

    The raw blocks are kept in the safetensors file ``cache_file`` after the first read: GGUFReader
    parses all of the file's metadata, the tokenizer's 49k-entry arrays included (~6 s for SmolLM2),
    and the cache loads in a fraction of a second."""
    if cache_file.is_file():
        blocks = load_file(cache_file)
    else:
        blocks = _read_q4_1_blocks(path)
        with staging_dir(cache_file) as tmp:  # written beside it, then renamed: never half a file
            save_file(blocks, tmp / cache_file.name)
            os.replace(tmp / cache_file.name, cache_file)
    out = {}
    for name, raw in blocks.items():
        groups = _q4_1_groups(raw)
        # llama.cpp's converter interleaves the rotary halves of q and k rows; transformers undoes it
        # on load, so the same row order is applied here (a row permutation: q, d and m alike).
        if name.endswith("self_attn.q_proj"):
            groups = _unpermute_rows(groups, num_heads)
        elif name.endswith("self_attn.k_proj"):
            groups = _unpermute_rows(groups, num_kv_heads)
        out[name] = groups
    return out


def _read_q4_1_blocks(path: Path) -> dict[str, torch.Tensor]:
    """HF module name -> the (N, K / 32 * 20) uint8 rows of Q4_1 blocks, as stored in the file."""
    reader = GGUFReader(str(path))
    arch = reader.fields["general.architecture"].contents()
    if arch != "llama":
        raise ValueError(f"{path}: a {arch!r} GGUF; only llama files are read for the 4-bit path")
    blocks = {}
    for tensor in reader.tensors:
        parts = tensor.name.split(".")  # blk, N, attn_q, weight
        if (
            tensor.tensor_type == GGMLQuantizationType.Q4_1
            and len(parts) == 4
            and parts[0] == "blk"
            and parts[2] in _LLAMA_LINEARS
        ):
            raw = np.array(tensor.data)  # a copy: the reader's array is a view of the memory-mapped file
            blocks[f"model.layers.{parts[1]}.{_LLAMA_LINEARS[parts[2]]}"] = torch.from_numpy(raw)
    return blocks


def _q4_1_groups(raw: torch.Tensor) -> Int4Groups:
    """(N, K / 32 * 20) uint8 rows of Q4_1 blocks -> Int4Groups of the (N, K) weight."""
    N = raw.shape[0]
    blocks = raw.reshape(N, -1, _Q4_1_BLOCK_BYTES)  # (N, G, 20)
    scale = blocks[..., 0:2].contiguous().view(torch.float16)[..., 0].float()  # (N, G)
    minimum = blocks[..., 2:4].contiguous().view(torch.float16)[..., 0].float()  # (N, G)
    nibbles = blocks[..., 4:]  # (N, G, 16)
    q = torch.cat([nibbles & 0x0F, nibbles >> 4], dim=-1)  # (N, G, 32): low nibbles are the first half
    return Int4Groups(q=q.reshape(N, -1).contiguous(), scale=scale, minimum=minimum)


def _unpermute_rows(groups: Int4Groups, heads: int) -> Int4Groups:
    """transformers' reverse of llama.cpp's q/k row permutation, on the rows of every field."""

    def rows(t: torch.Tensor) -> torch.Tensor:  # (N, ...) -> (N, ...)
        n = t.shape[0]
        return t.reshape(heads, n // heads // 2, 2, *t.shape[1:]).transpose(1, 2).reshape(t.shape)

    return Int4Groups(
        q=rows(groups.q).contiguous(),
        scale=rows(groups.scale).contiguous(),
        minimum=rows(groups.minimum).contiguous(),
    )
