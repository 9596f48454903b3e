"""Greedy decoding on the `llm` graph with the KV cache kept inside ONNX Runtime, updated in place.

The cache is one buffer per layer and kind, [1,kv,capacity,hd], allocated once per generation on
the provider's device (`KVCache`). Every `llm` call binds the same buffer as `past_key_values.*`
and as `present.*`: the graph's TensorScatter then writes the new rows at positions
start..start+S-1 in place (docs/bundle.md, "llm"), so no step copies the cache and the prompt is
never fed again. Only `logits` (the last position's, [1,1,V]) and `hidden_states` ([1,S,H]) come
back to the CPU. `step` is that one call, public for teacher-forced use (benchmarks feed a fixed
token sequence).

Hidden states follow Sa2VA (`predict_forward`): its hidden states cover the inputs
``sequences[:-1]``, so a token's hidden state is the one computed when it is the *input*; the
last generated token (the stop token, or whatever came at max_new_tokens) gets none.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from gondola_rt.errors import PlannerError


@dataclass
class Generation:
    token_ids: list[int]  # generated tokens, the stop token included when one came
    stopped: bool  # ended on a stop token (else max_new_tokens)
    # hidden state (H,) of every generated token that was fed back as input, by its index in token_ids
    hidden_of: dict[int, NDArray[np.float32]] = field(default_factory=dict)
    prefill_ms: float = 0.0
    decode_ms: float = 0.0

    def hidden_states_of(self, token_id: int) -> list[NDArray[np.float32]]:
        """Hidden states of the fed-back occurrences of `token_id`, in generation order."""
        return [self.hidden_of[i] for i in sorted(self.hidden_of) if self.token_ids[i] == token_id]


@dataclass
class KVCache:
    """The `llm`'s past = present buffers: `buffers[2*i]` / `[2*i+1]` are layer i's key / value,
    each an OrtValue [1,kv,capacity,hd]. They start zero-filled: the graph's attention spans the
    whole buffer with the rows at or beyond start+S masked out, which needs them finite
    (docs/bundle.md). `host` keeps the numpy arrays that CPU OrtValues share memory with."""

    buffers: list[Any]
    capacity: int
    host: list[Any] = field(default_factory=list)


class GreedyDecoder:
    """Drives one `llm` session (and `embed_tokens` for the generated tokens)."""

    def __init__(self, llm: Any, embed_tokens: Any, *, num_layers: int, num_kv_heads: int, head_dim: int,
                 device: str = "cpu") -> None:
        self.llm, self.embed = llm, embed_tokens
        self.past_names = [f"past_key_values.{i}.{k}" for i in range(num_layers) for k in ("key", "value")]
        self.present_names = [f"present.{i}.{k}" for i in range(num_layers) for k in ("key", "value")]
        self.num_kv_heads, self.head_dim = num_kv_heads, head_dim
        self.device = device

    def new_cache(self, capacity: int) -> KVCache:
        """Zero-filled buffers for `capacity` positions on the decoder's device (on a GPU, one copy
        from the host per plan)."""
        import onnxruntime as ort

        if capacity < 1:
            raise PlannerError(f"KV cache capacity must be >= 1, got {capacity}")
        host = [np.zeros((1, self.num_kv_heads, int(capacity), self.head_dim), np.float32) for _ in self.past_names]
        buffers = [ort.OrtValue.ortvalue_from_numpy(a, self.device, 0) for a in host]
        return KVCache(buffers, int(capacity), host if self.device == "cpu" else [])

    def step(self, io: Any, embeds: NDArray[np.float32], start: int, cache: KVCache) -> tuple[
            NDArray[np.float32], NDArray[np.float32]]:
        """One `llm` run on `io` (`self.llm.io_binding()`): `embeds` [1,S,H] at positions start..start+S-1,
        attending to the cache's first `start` rows and writing its rows start..start+S-1 ->
        last-position logits [1,1,V], hidden states [1,S,H]."""
        s = embeds.shape[1]
        if start + s > cache.capacity:
            raise PlannerError(f"KV cache of {cache.capacity} positions cannot take positions {start}..{start + s - 1}")
        io.clear_binding_inputs()
        io.clear_binding_outputs()
        keep = [np.ascontiguousarray(embeds, np.float32), np.ones((1, start + s), np.int64),
                np.arange(start, start + s, dtype=np.int64)[None]]
        io.bind_cpu_input("inputs_embeds", keep[0])
        io.bind_cpu_input("attention_mask", keep[1])
        io.bind_cpu_input("position_ids", keep[2])
        io.bind_output("logits", "cpu")  # get_outputs() follows the binding order
        io.bind_output("hidden_states", "cpu")
        for past, present, buf in zip(self.past_names, self.present_names, cache.buffers):
            io.bind_ortvalue_input(past, buf)
            io.bind_ortvalue_output(present, buf)
        self.llm.run_with_iobinding(io)
        outs = io.get_outputs()
        return outs[0].numpy(), outs[1].numpy()

    def embed_ids(self, ids: NDArray[np.int64]) -> NDArray[np.float32]:
        return self.embed.run(["inputs_embeds"], {"input_ids": np.asarray(ids, np.int64).reshape(1, -1)})[0]

    def generate(self, prompt_embeds: NDArray[np.float32], *, stop_ids: Sequence[int], max_new_tokens: int,
                 keep_hidden_of: Sequence[int] = ()) -> Generation:
        """Greedy tokens after `prompt_embeds` [1,S,H]; hidden states kept for `keep_hidden_of` ids."""
        if prompt_embeds.ndim != 3 or prompt_embeds.shape[0] != 1:
            raise PlannerError(f"prompt embeddings must be [1,S,H], got {prompt_embeds.shape}")
        stop, keep_ids = set(int(i) for i in stop_ids), set(int(i) for i in keep_hidden_of)
        io = self.llm.io_binding()
        t0 = time.perf_counter()
        pos = prompt_embeds.shape[1]
        cache = self.new_cache(pos + max(int(max_new_tokens), 1))
        logits, _ = self.step(io, prompt_embeds, 0, cache)
        tok = int(np.argmax(logits[0, -1]))
        gen = Generation([tok], tok in stop)
        t1 = time.perf_counter()
        gen.prefill_ms = (t1 - t0) * 1e3
        while not gen.stopped and len(gen.token_ids) < max_new_tokens:
            logits, hidden = self.step(io, self.embed_ids(np.array([tok])), pos, cache)
            if tok in keep_ids:
                gen.hidden_of[len(gen.token_ids) - 1] = hidden[0, -1].copy()
            pos += 1
            tok = int(np.argmax(logits[0, -1]))
            gen.token_ids.append(tok)
            gen.stopped = tok in stop
        gen.decode_ms = (time.perf_counter() - t1) * 1e3
        return gen
