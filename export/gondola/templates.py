"""The xtuner/Sa2VA prompt templates a Gondola checkpoint can name (`config.json` `template`).

Values as in Sa2VA's `templates.py` (`PROMPT_TEMPLATE`) for the LLM families Sa2VA ships:
`qwen_chat` (Sa2VA-1B, Sa2VA-4B-Qwen), `phi3_chat` (Sa2VA-4B), `internlm2_chat` (8B/26B).
"""

from __future__ import annotations

from gondola_rt.bundle import ChatTemplate

TEMPLATES: dict[str, dict] = {
    "qwen_chat": dict(
        SYSTEM="<|im_start|>system\n{system}<|im_end|>\n",
        INSTRUCTION="<|im_start|>user\n{input}<|im_end|>\n<|im_start|>assistant\n",
        SUFFIX="<|im_end|>",
        SUFFIX_AS_EOS=True,
        SEP="\n",
        STOP_WORDS=["<|im_end|>", "<|endoftext|>"],
    ),
    "phi3_chat": dict(
        SYSTEM="<|system|>\n{system}<|end|>\n",
        INSTRUCTION="<|user|>\n{input}<|end|>\n<|assistant|>\n",
        SUFFIX="<|end|>",
        SUFFIX_AS_EOS=True,
        SEP="\n",
        STOP_WORDS=["<|end|>"],
    ),
    "internlm2_chat": dict(
        SYSTEM="<|im_start|>system\n{system}<|im_end|>\n",
        INSTRUCTION="<|im_start|>user\n{input}<|im_end|>\n<|im_start|>assistant\n",
        SUFFIX="<|im_end|>",
        SUFFIX_AS_EOS=True,
        SEP="\n",
        STOP_WORDS=["<|im_end|>"],
    ),
}


def chat_template(name: str) -> ChatTemplate:
    """The named template as the runtime's `ChatTemplate` (Sa2VA maps '-' to '_' in names)."""
    key = name.replace("-", "_")
    if key not in TEMPLATES:
        raise KeyError(f"unknown chat template {name!r}; known templates: {', '.join(sorted(TEMPLATES))}")
    t = TEMPLATES[key]
    return ChatTemplate(
        name=key,
        instruction=t["INSTRUCTION"],
        stop_words=tuple(t["STOP_WORDS"]),
        system=t.get("SYSTEM", ""),
        suffix=t.get("SUFFIX", ""),
    )
