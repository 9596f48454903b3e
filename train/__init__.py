"""Training Gondola planners from scratch (torch side; the runtime in gondola_rt/ never imports this).

`nano` holds the `gondola-nano` config and tokenizer, `data` reads the `gondola-rt data build`
datasets, `losses` the paper's objectives, `train_planner` the training loop, `eval_onnx` the
offline metrics through the runtime's ONNX planner.
"""
