"""The Rust int4 kernels (rust_core/src/ort_op/) swapped into an int4 graph at load time, on the
CPU execution provider only: the bundle keeps standard ONNX ops, and this package rewrites the
loaded graph in memory.

One-way: `rewrite` (levels, the GONDOLA_CPU_KERNELS switch, the rewritten graph's bytes) uses
`fuse_decode_layers` (one op per decoder layer), which uses `matmul_q4` (one op per int4 matmul,
and the ONNX node helpers). Nothing is imported here, so the rewrite loads only when a bundle asks.
"""
